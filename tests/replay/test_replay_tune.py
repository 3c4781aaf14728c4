"""Gain tuning on the identified plant (replay.offline.tune), on a short simulated identification ride."""

import math

import numpy as np
import pytest

from htv_ctrl.closedloop import zero_order_hold
from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import PlantChannel
from replay.vehicle.excitation import Excitation
from replay.offline.identify import identify
from replay.offline.simulated import simulate_ride
from replay.offline.tune import (PENALTY, NoSafeCandidate, SearchSpace, TuneError, TuneLimits, build_problem, markdown,
                         reconstruct_disturbance, tune, write_report)

EXCITATION = Excitation(start_s=5.0, stop_s=14.0, seed=1)


@pytest.fixture(scope="module")
def ride():
    """14.5 s of the 85 kg rider, excited over 5-14 s, and its identification."""
    sim = simulate_ride(ControllerConfig(), "85", "lean-and-turn", 14.5, seed=1, excitation=EXCITATION)
    assert sim.summary["faults"] == []
    return sim.arrays, identify(sim.arrays, window=EXCITATION.window)


@pytest.fixture(scope="module")
def problem(ride):
    arrays, identification = ride
    return build_problem(arrays, identification, ControllerConfig(), "mixed")


@pytest.fixture(scope="module")
def tuned(problem):
    return tune(problem, seed=0, maxiter=3, popsize=4)


def test_the_reconstructed_disturbance_is_the_one_that_drove_the_model():
    plant, T = PlantChannel(11.0, 0.0, -0.06), 0.005
    ad, bd = zero_order_hold(plant, T)
    rng = np.random.default_rng(0)
    u, f = rng.normal(0.0, 5.0, 200), rng.normal(0.0, 2.0, 200)
    states = [np.array([0.01, 0.0])]
    for k in range(199):
        states.append(ad @ states[-1] + bd * (u[k] + f[k]))
    x, xdot = np.array(states).T
    np.testing.assert_allclose(reconstruct_disturbance(plant, T, x, xdot, u), f[:199], rtol=1e-7, atol=1e-9)


def test_the_model_rerun_with_the_original_configuration_follows_the_log(tuned):
    rerun = tuned.document()["model_rerun"]
    for channel in ("pitch", "yaw"):
        assert rerun[channel]["correlation"] > 0.8
        assert rerun[channel]["rms_difference_deg"] < 0.6 * rerun[channel]["rms_logged_deg"]


def test_the_original_scores_2_and_the_tuned_configuration_is_not_worse(problem, tuned):
    assert tuned.before["feasible"] and tuned.before["objective"] == pytest.approx(2.0, rel=1e-12)
    assert tuned.after["feasible"] and tuned.after["objective"] <= tuned.before["objective"]
    for channel in ("pitch", "yaw"):   # the vectorised scores are the scalar path's, by htv_ctrl.metrics
        for side in (tuned.before, tuned.after):
            assert side[channel]["iae"] == pytest.approx(side[channel]["scalar_iae"], rel=1e-9)
            assert side[channel]["effort"] == pytest.approx(side[channel]["scalar_effort"], rel=1e-9)
    for (channel, key), (low, high) in problem.space.bounds.items():
        assert low <= getattr(getattr(tuned.tuned, channel), key) <= high


def test_the_tuned_configuration_round_trips_toml_and_carries_the_identified_plant(problem, tuned):
    again = ControllerConfig.from_toml(tuned.tuned.to_toml())
    assert again == tuned.tuned
    assert again.pitch.b == problem.plants[0].b and again.yaw.b == problem.plants[1].b


def test_the_tuned_configuration_rides_the_simulator(tuned):
    sim = simulate_ride(tuned.tuned, "85", "lean-and-turn", 5.0, seed=2)
    assert sim.summary["faults"] == []
    assert sim.summary["max_abs_pitch_deg"] < 10.0


@pytest.mark.parametrize("objective", ["iae", "effort"])
def test_each_objective_improves_its_own_measure(ride, objective):
    arrays, identification = ride
    result = tune(build_problem(arrays, identification, ControllerConfig(), objective), seed=1, maxiter=2, popsize=3)
    key = "iae" if objective == "iae" else "effort"
    before = sum(result.before[c][key] / result.before[c][key] for c in ("pitch", "yaw"))
    after = sum(result.after[c][key] / result.before[c][key] for c in ("pitch", "yaw"))
    assert after <= before == 2.0


def test_the_search_is_deterministic_for_a_seed(problem):
    first, second = (tune(problem, seed=5, maxiter=1, popsize=2) for _ in range(2))
    assert first.tuned == second.tuned and first.after == second.after


def test_a_candidate_beyond_a_limit_is_rejected(ride, problem):
    arrays, identification = ride
    vector = problem.vector(problem.config)
    fast = vector.copy()
    fast[problem.space.keys.index(("pitch", "omega_n"))] = 40.0       # asks ~190 N*m of a 49 N*m drive
    ev = problem.evaluate(np.column_stack([vector, fast]))
    assert list(ev.feasible) == [True, False]
    assert ev.runs["pitch"].peak_abs_u[1] > problem.limits.torque_max
    assert ev.objective[1] > PENALTY > ev.objective[0]
    strict = TuneLimits.from_config(ControllerConfig(), max_tilt=math.radians(0.2))  # below the ride's own tilt
    tight = build_problem(arrays, identification, ControllerConfig(), "iae", limits=strict)
    assert not tight.evaluate_config(ControllerConfig()).feasible[0]
    with pytest.raises(NoSafeCandidate, match="no candidate"):
        tune(tight, maxiter=1, popsize=2)


def test_bad_settings_are_refused(ride):
    arrays, identification = ride
    with pytest.raises(ConfigError, match="unknown objective"):
        build_problem(arrays, identification, ControllerConfig(), "speed")
    with pytest.raises(ConfigError, match="fall_pitch"):
        TuneLimits.from_config(ControllerConfig(), max_tilt=math.radians(45.0))
    with pytest.raises(ConfigError, match="adaptive"):
        build_problem(arrays, identification, ControllerConfig().with_settings(["regulator=state_feedback"]))
    with pytest.raises(TuneError, match="holds only"):
        build_problem(arrays, identification, ControllerConfig(), window=(100.0, 101.0))


def test_search_space_keeps_the_signs_and_holds_the_original():
    config = ControllerConfig().with_settings(["yaw.gamma_robust=0.0"])
    space = SearchSpace.around(config)
    assert space.bounds["pitch", "gamma"] == (10 * config.pitch.gamma, 0.0)
    assert space.bounds["yaw", "gamma"] == (0.0, 10 * config.yaw.gamma)
    assert ("yaw", "gamma_robust") not in space.bounds                  # configured 0: stays 0
    low, high = space.bounds["pitch", "omega_n"]
    assert low < config.pitch.omega_n < high


def test_the_report_has_markdown_json_and_png(tuned, tmp_path):
    paths = write_report(tuned, tmp_path / "report")
    text = markdown(tuned)
    assert "| pitch.omega_n |" in text and "model rerun" in text
    assert (tmp_path / "report" / "tune.md").read_text() == text
    import json
    doc = json.loads((tmp_path / "report" / "tune.json").read_text())
    assert doc["objective"] == "mixed" and doc["after"]["objective"] == tuned.after["objective"]
    assert open(paths["figure"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"


def test_parameters_on_a_bound_of_the_search_box_are_named(tuned):
    """The real tune result with two of its parameters moved to the edge of the box:
    within 1 % of a bound counts (relative to the bound, or to the width at a zero bound)."""
    import dataclasses

    from replay.offline.tune import bounds_sentence

    bounds = tuned.problem.space.bounds
    high_w, (low_g, high_g) = bounds["pitch", "omega_n"][1], bounds["yaw", "gamma"]
    edged = tuned.tuned.with_settings([f"pitch.omega_n={high_w * 0.995!r}", f"yaw.gamma={low_g + 0.005 * high_g!r}",
                                       f"pitch.xi={(bounds['pitch', 'xi'][1]) * 0.98!r}"])
    found = dataclasses.replace(tuned, tuned=edged).on_bounds()
    named = {(e["parameter"], e["side"]) for e in found}
    assert ("pitch.omega_n", "upper") in named and ("yaw.gamma", "lower") in named
    assert all(e["parameter"] != "pitch.xi" for e in found)   # 2 % below its bound: not on it
    assert f"pitch.omega_n {high_w * 0.995:.4g} (upper bound {high_w:.4g})" in bounds_sentence(found)
