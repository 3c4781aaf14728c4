"""The named controller configurations (replay.offline.controllers): each builds, ``paper`` is the
paper's printed law, ``lqr`` is the Riccati solution on the nominal plant and rides."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.linalg

from htv_ctrl.config import ControllerConfig, RegulatorConfig
from htv_ctrl.controller import Controller
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import NOMINAL_RIDER_KG, RIDERS, linearise, rider_of, vehicle_params
from replay.offline import controllers, sweep

PLANT_KEYS = {"a_pos", "a_vel", "b"}   # the vehicle's nominal plant, shared by every controller


@pytest.mark.parametrize("name", ["default", "paper", "fixed", "lqr", "state_feedback"])
def test_every_named_configuration_builds_a_controller(name):
    config = controllers.controller_config(name)
    state = Controller(config).initial_state()
    for channel in ("pitch", "yaw"):
        assert math.isfinite(getattr(state, channel).kp_hat) and math.isfinite(getattr(state, channel).kd_hat)
    assert ControllerConfig.from_toml(config.to_toml()) == config   # data, as a ride log records it


def test_paper_is_the_printed_law_of_the_experiments():
    paper = controllers.controller_config("paper")
    assert paper.regulator == "adaptive"
    assert (paper.pitch.gamma, paper.yaw.gamma) == (-4.3, 2.34)                          # γ1, γ3 (§4.4)
    assert (paper.pitch.omega_n, paper.yaw.omega_n, paper.pitch.xi, paper.yaw.xi) == (5.0, 10.0, 0.707, 0.707)
    assert (paper.pitch.gamma_robust, paper.yaw.gamma_robust) == (-20.0, 2.0)
    for channel in (paper.pitch, paper.yaw):
        assert channel.robust == "tanh" and (channel.tanh_a, channel.tanh_b, channel.tanh_cap) == (500.0, 50.0, 5000.0)
        assert channel.kp_init == channel.kd_init == "matched" and channel.k_robust_init == 0.0
        assert channel.projection_ratio == channel.leakage == channel.dead_zone == channel.k_robust_max == 0.0
    state = Controller(paper).initial_state()
    assert state.pitch.k_robust == 0.0 and state.pitch.kp_hat < 0.0 < state.yaw.kp_hat


def test_paper_pins_every_law_key_so_a_new_default_does_not_change_it():
    """A key added to the regulators must be pinned in ``paper`` (or be the plant's)."""
    pinned = {a.split("=")[0] for a in controllers.PAPER_LAW}
    law_keys = {f.name for f in dataclasses.fields(RegulatorConfig)} - PLANT_KEYS
    assert pinned == {"regulator"} | {f"{channel}.{key}" for channel in ("pitch", "yaw") for key in law_keys}


def test_lqr_gains_are_scipys_riccati_solution_on_the_nominal_plant():
    """Bryson's rule: 2°, 20°/s and 49 N·m for pitch; 2°, 20°/s and 49 N·m for yaw."""
    nominal = linearise(vehicle_params(RIDERS[NOMINAL_RIDER_KG]))
    q = np.diag([1.0 / math.radians(2.0) ** 2, 1.0 / math.radians(20.0) ** 2])
    r = np.array([[1.0 / 49.0 ** 2]])
    state = Controller(controllers.controller_config("lqr")).initial_state()
    poles = {}
    for channel, plant in (("pitch", nominal.pitch), ("yaw", nominal.yaw)):
        a, b = plant.matrices()
        k = (b.T @ scipy.linalg.solve_continuous_are(a, b, q, r)) / r[0, 0]
        got = getattr(state, channel)
        np.testing.assert_allclose([got.kp_hat, got.kd_hat], k.ravel(), rtol=1e-9)
        poles[channel] = np.sort_complex(np.linalg.eigvals(a - b @ k))
    # the closed loop docs/baseline.md reports: pitch ωn 9.29 rad/s, ξ 0.88; yaw real poles −10.1, −79.4
    pitch = poles["pitch"][0]
    assert abs(pitch) == pytest.approx(9.29, abs=0.01) and -pitch.real / abs(pitch) == pytest.approx(0.882, abs=0.001)
    np.testing.assert_allclose(poles["yaw"].real, [-79.37, -10.08], atol=0.01)
    assert np.all(poles["yaw"].imag == 0.0)


def test_settings_apply_after_the_named_ones_and_may_override_them():
    assert controllers.controller_config("paper", ["pitch.gamma=-1"]).pitch.gamma == -1.0
    assert controllers.controller_config("lqr", ["rate_hz=100"]).rate_hz == 100.0
    with pytest.raises(ConfigError, match="unknown controller"):
        controllers.controller_config("lqr2")


def test_the_lqr_baseline_rides_the_nominal_rider():
    ride = sweep.run_ride(sweep.SweepTask(rider_of(85, 1.75), "lean-and-turn", "none", 0, "lqr", 8.0))
    assert ride["error"] is None and not ride["fell"] and ride["cycles"] >= 1600
    assert ride["gains_end"] == ride["gains_start"]          # designed once: no adaptation
    assert ride["ride_faults"] == []                         # nothing but the ride end's controlled stop
