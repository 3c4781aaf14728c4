"""The controller configuration: TOML ⇄ dataclass ⇄ dict, validation naming the key."""

import pytest

from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError


def test_default_round_trips_through_toml_and_dict():
    cfg = ControllerConfig()
    assert ControllerConfig.from_toml(cfg.to_toml()) == cfg
    assert ControllerConfig.from_dict(cfg.to_dict()) == cfg


def test_sections_are_named_for_the_user():
    d = ControllerConfig().to_dict()
    assert {"pitch", "yaw", "filter", "limits", "rate_hz", "drive", "baseline"} <= set(d)
    for channel in ("pitch", "yaw"):
        assert {"omega_n", "xi", "gamma", "gamma_robust", "kp_init", "kd_init", "k_robust_init",
                "robust", "tanh_a", "tanh_b", "tanh_cap"} <= set(d[channel])


def test_partial_toml_takes_defaults_for_the_rest():
    cfg = ControllerConfig.from_toml("rate_hz = 500\n[pitch]\nomega_n = 6.0\nkp_init = -700\n")
    assert cfg.rate_hz == 500.0 and cfg.pitch.omega_n == 6.0 and cfg.pitch.kp_init == -700.0
    assert cfg.yaw == ControllerConfig().yaw


def test_dotted_settings_change_exactly_what_they_name():
    base = ControllerConfig()
    cfg = base.with_settings(["pitch.omega_n=6", "yaw.gamma=3", "filter.kind=lpf", "baseline.yaw.method=lqr"])
    assert cfg.pitch.omega_n == 6.0 and cfg.yaw.gamma == 3.0 and cfg.filter.kind == "lpf"
    assert cfg.baseline.yaw.method == "lqr"
    d, d0 = cfg.to_dict(), base.to_dict()
    d["pitch"]["omega_n"], d["yaw"]["gamma"], d["filter"]["kind"] = 5.0, 2.34, "kalman"
    d["baseline"]["yaw"]["method"] = "poles"
    assert d == d0


@pytest.mark.parametrize("text,message", [
    ("rate_hz = 20", "rate_hz must be >= 50.0"),
    ("rate_hz = 2000", "rate_hz must be <= 1000.0"),
    ("[pitch]\nomegan = 5", "unknown config key pitch.omegan"),
    ("colour = 1", "unknown config key colour"),
    ("[pitch]\ngamma = 4.3", r"pitch.gamma \(γ1\) must be <= 0"),
    ("[yaw]\ngamma_robust = -1.0", r"yaw.gamma_robust \(γ4\) must be >= 0"),
    ("[pitch]\nb = 0.01", r"pitch.b \(B4\) must be < 0"),
    ("[pitch]\nomega_n = -1", "pitch.omega_n must be > 0.0"),
    ("[pitch]\nomega_n = \"fast\"", "pitch.omega_n must be float"),
    ("[pitch]\nkp_init = \"auto\"", "pitch.kp_init must be a number or \"matched\""),
    ("[pitch]\nrobust = \"smooth\"", "pitch.robust must be one of tanh, sign, off"),
    ("[filter]\ntheta_cutoff_hz = 150", "filter.theta_cutoff_hz must be below the Nyquist"),
    ("[limits]\nduty_max = 1.5", "limits.duty_max must be <= 1.0"),
    ("[baseline.pitch]\nr = 0", "baseline.pitch.r must be > 0.0"),
    ("pitch = 3", "pitch must be a table"),
    ("rate_hz = ", "config: not valid TOML"),
])
def test_bad_configs_name_the_key(text, message):
    with pytest.raises(ConfigError, match=message):
        ControllerConfig.from_toml(text)


@pytest.mark.parametrize("setting,message", [
    ("pitch.nope=1", "unknown config key pitch.nope"),
    ("nope.x=1", "unknown config key nope"),
    ("pitch=1", "unknown config key pitch"),
    ("pitch.omega_n", "--set needs KEY=VALUE"),
    ("pitch.gamma=1", r"pitch.gamma \(γ1\) must be <= 0"),
])
def test_bad_settings_name_the_key(setting, message):
    with pytest.raises(ConfigError, match=message):
        ControllerConfig().with_settings([setting])


def test_load_reports_a_missing_file(tmp_path):
    with pytest.raises(ConfigError, match="cannot read config"):
        ControllerConfig.load(tmp_path / "missing.toml")
    path = tmp_path / "c.toml"
    path.write_text(ControllerConfig().with_settings(["rate_hz=400"]).to_toml())
    assert ControllerConfig.load(path).rate_hz == 400.0


def test_a_key_missing_from_a_logged_config_takes_its_legacy_value():
    """Logs are forever: a key added after a log was written gets the value that
    reproduces the code of that time, not today's default (configio's ``legacy``)."""
    import dataclasses

    from htv_ctrl import configio

    @dataclasses.dataclass(frozen=True)
    class Inner:
        old: float = 1.0
        new: float = dataclasses.field(default=2.0, metadata={"legacy": 0.0})

    @dataclasses.dataclass(frozen=True)
    class Outer:
        kept: Inner = dataclasses.field(default_factory=Inner)
        added: Inner = dataclasses.field(default_factory=Inner)

    logged = {"kept": {"old": 5.0}}
    assert configio.from_dict(Outer, logged) == Outer(Inner(5.0, 2.0), Inner(1.0, 2.0))
    assert configio.from_dict(Outer, logged, legacy=True) == Outer(Inner(5.0, 0.0), Inner(1.0, 0.0))
    assert configio.from_dict(Outer, {"kept": {"old": 5.0, "new": 3.0}}, legacy=True).kept.new == 3.0
