"""The vectorised candidate path against the scalar closed loop (htv_ctrl.closedloop)."""

import math

import numpy as np
import pytest

from htv_ctrl.closedloop import SampledSignal, simulate_digital, zero_order_hold
from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.metrics import control_effort, iae
from htv_ctrl.model import PlantChannel
from replay.offline.candidates import Candidates, ChannelInputs, closed_loop_radius, measure_throughput, simulate

STEPS = 600


def _case(channel: str, settings: list[str], reference_step: float, seed: int):
    """Five candidates spread around ``config``'s regulator of ``channel`` with adaptation
    rates large enough to move the gains, on a plant 10 % off the nominal, driven by a
    random disturbance (and a reference step when ``reference_step``)."""
    config = ControllerConfig().with_settings(settings)
    cfg = getattr(config, channel)
    rng = np.random.default_rng(seed)
    n = 5
    cands = Candidates.from_config(channel, config, cfg.omega_n * rng.uniform(0.5, 2.0, n),
                                   cfg.xi * rng.uniform(0.5, 2.0, n), cfg.gamma * rng.uniform(1e3, 1e4, n),
                                   cfg.gamma_robust * rng.uniform(1.0, 50.0, n))
    plant = PlantChannel(cfg.a_pos * 1.1, cfg.a_vel, cfg.b * 0.9)
    reference = np.where(np.arange(STEPS) >= STEPS // 2, reference_step, 0.0)
    inputs = ChannelInputs(plant, config.period_s, rng.normal(0.0, 3.0, STEPS), reference, (0.03, -0.1))
    return cands, inputs, cfg.derivative


CASES = {
    "pitch, tanh, reference step": ("pitch", [], 0.02),
    "yaw, tanh, zero reference": ("yaw", [], 0.0),
    "pitch, sign, difference, every option": ("pitch", ["pitch.robust=sign", "pitch.derivative=difference",
                                                        "pitch.leakage=0.2", "pitch.dead_zone=1e-5",
                                                        "pitch.projection_ratio=1.5", "pitch.k_robust_max=3"], 0.01),
    "yaw, tanh, difference, kp fixed": ("yaw", ["yaw.derivative=difference", "yaw.kp_init=20.0",
                                                "yaw.k_robust_init=0.5"], 0.0),
}


@pytest.mark.parametrize("name", CASES)
def test_vectorised_equals_the_scalar_closed_loop_to_1e_9(name):
    channel, settings, step = CASES[name]
    cands, inputs, derivative = _case(channel, settings, step, seed=len(name))
    run = simulate(cands, inputs, record=True, chunk=2)
    T = inputs.period_s
    moved = 0.0
    for i in range(len(cands)):
        reg = cands.regulator(i)
        resp = simulate_digital(reg, inputs.plant, SampledSignal(inputs.reference, T),
                                SampledSignal(inputs.disturbance, T), (STEPS - 1) * T, T, inputs.x0, derivative)
        assert resp.t.size == STEPS
        for mine, theirs in ((run.x_rec[:, i], resp.x), (run.xdot_rec[:, i], resp.xdot), (run.u_rec[:, i], resp.u),
                             (run.kp_rec[:, i], resp.kp_hat), (run.kd_rec[:, i], resp.kd_hat),
                             (run.k_rec[:, i], resp.k_robust)):
            np.testing.assert_allclose(mine, theirs, rtol=1e-9, atol=1e-12)
        assert run.iae[i] == pytest.approx(iae(resp.t, resp.error), rel=1e-9)
        assert run.effort[i] == pytest.approx(control_effort(resp.t, resp.u), rel=1e-9)
        assert run.peak_abs_e[i] == pytest.approx(np.max(np.abs(resp.error)), rel=1e-9)
        assert run.peak_abs_u[i] == pytest.approx(np.max(np.abs(resp.u)), rel=1e-9)
        moved = max(moved, abs(resp.kd_hat[-1] / resp.kd_hat[0] - 1.0), abs(resp.kp_hat[-1] / resp.kp_hat[0] - 1.0))
        assert run.finite[i]
    assert moved > 1e-3, "the adaptation must move the gains for the comparison to mean anything"


def test_final_gains_are_the_scalar_regulators_after_its_last_adaptation():
    cands, inputs, derivative = _case("pitch", [], 0.0, seed=3)
    run = simulate(cands, inputs)
    reg = cands.regulator(1)
    T = inputs.period_s
    # one step more: the scalar gains at sample STEPS are ours after the last step
    resp = simulate_digital(reg, inputs.plant, SampledSignal(inputs.reference, T), SampledSignal(inputs.disturbance, T),
                            STEPS * T, T, inputs.x0, derivative)
    assert run.kp[1] == pytest.approx(resp.kp_hat[STEPS], rel=1e-9)
    assert run.k_robust[1] == pytest.approx(resp.k_robust[STEPS], rel=1e-9)


def test_chunking_does_not_change_a_bit():
    cands, inputs, _ = _case("yaw", [], 0.0, seed=4)
    whole, pieces = simulate(cands, inputs), simulate(cands, inputs, chunk=2)
    for field in ("iae", "effort", "peak_abs_e", "peak_abs_u", "kp", "kd", "k_robust"):
        np.testing.assert_array_equal(getattr(whole, field), getattr(pieces, field))


def test_closed_loop_radius_of_model_matching_is_the_reference_models():
    # the matched loop has the poles of s² + 2ξωn s + ωn²; sampled fast, |z| → exp(−ξ ωn T)
    plant, T = PlantChannel(11.4, 0.0, -0.06), 1e-4
    omega_n, xi = np.array([3.0, 5.0, 12.0]), np.array([0.3, 0.707, 0.9])
    cands = Candidates(Candidates.from_config("pitch", ControllerConfig(), 5.0, 0.7, -1.0, -1.0,
                                              design_plant=plant).template, omega_n, xi, -1.0, -1.0)
    kp, kd = cands.initial_gains()
    radius = closed_loop_radius(plant, T, kp, kd)
    np.testing.assert_allclose(np.log(radius) / T, -xi * omega_n, rtol=2e-3)
    assert np.all(closed_loop_radius(plant, T, -kp, kd) > 1.0)          # positive feedback: unstable
    assert np.all(closed_loop_radius(plant, T, kp, kd, "difference") < 1.0)


def test_zero_order_hold_is_exact_for_the_double_integrator():
    ad, bd = zero_order_hold(PlantChannel(0.0, 0.0, 2.0), 0.1)
    np.testing.assert_allclose(ad, [[1.0, 0.1], [0.0, 1.0]], atol=1e-15)
    np.testing.assert_allclose(bd, [2.0 * 0.1 ** 2 / 2.0, 2.0 * 0.1], rtol=1e-12)


def test_bad_candidates_and_inputs_are_refused():
    config = ControllerConfig()
    with pytest.raises(ConfigError, match="sign of b"):
        Candidates.from_config("pitch", config, [5.0], [0.7], [4.3], [-20.0])       # γ1 > 0 with B4 < 0
    with pytest.raises(ConfigError, match="omega_n and xi"):
        Candidates.from_config("yaw", config, [0.0], [0.7], [2.0], [2.0])
    with pytest.raises(ConfigError, match="equal length"):
        ChannelInputs(PlantChannel(1.0, 0.0, -1.0), 0.005, np.zeros(10), np.zeros(9), (0.0, 0.0))
    with pytest.raises(ConfigError, match="adaptive"):
        Candidates.from_config("pitch", config.with_settings(["regulator=state_feedback"]), [5.0], [0.7], [-1.0],
                               [-1.0])


def test_measure_throughput_reports_its_run():
    out = measure_throughput(n_candidates=64, steps=50, chunk=32)
    assert out["n_candidates"] == 64 and out["steps"] == 50 and out["chunk"] == 32 and out["channel"] == "pitch"
    assert out["seconds"] > 0 and math.isclose(out["candidate_steps_per_s"], 64 * 50 / out["seconds"])
