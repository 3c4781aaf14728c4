"""The identification excitation: a known band-limited torque added to the commands of a
ride (``htv ride --excite``), and the pipeline that carries it.

In closed loop the rider's lean — the excitation of an ordinary ride — is not measured and
enters exactly like the plant's own terms; a known torque uncorrelated with it makes A43, B4
and B6 identifiable (:mod:`replay.offline.identify`, docs/identification.md).  It runs on the
vehicle, inside the ride loop, so it lives beside the pipeline."""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field
from typing import ClassVar

import numpy as np

from htv_ctrl import configio
from htv_ctrl.config import ControllerConfig
from htv_ctrl.errors import ConfigError
from htv_ctrl.supervisor import Mode
from htv_hw.devices import DeviceSet
from htv_hw.hal import Sample
from replay.vehicle.pipeline import Pipeline, PipelineOutput, PipelineState

#: the supervisor's threshold on the Kalman NIS during an identification ride: the
#: excitation accelerates the vehicle without the filter's acceleration compensation
#: knowing, so the tilt sensor disagrees with the gyro (NIS up to ≈ 0.75 at the default
#: excitation, against the default threshold 0.5); a failed gyro drives the NIS far higher
IDENTIFICATION_NIS_THRESHOLD = 2.0


@dataclass(frozen=True, slots=True)
class Excitation:
    """A known band-limited torque added to the commands for identification.

    Gaussian noise from ``seed`` through a second-order Butterworth band-pass ``band_hz``
    (low, high) [Hz], scaled to ``pitch_torque_rms`` on Cθ and ``yaw_torque_rms`` on Cδ
    [N·m], on from ``start_s`` to ``stop_s`` [s of ride time] with raised-cosine ramps of
    ``ramp_s`` [s].  The defaults (docs/identification.md): 6 and 3 N·m rms at
    0.3–4 Hz, about the regulators' own torques in steady riding; A43 needs the low
    frequencies.  It waits 8 s for the vehicle to set off (excited from rest, it can
    topple) and stops at 39.5 s, before the lean-and-turn scenario's stop."""

    SECTION: ClassVar[str] = "excitation"

    pitch_torque_rms: float = field(default=6.0, metadata={"min": 0.0, "unit": "N·m", "doc": "rms torque on Cθ"})
    yaw_torque_rms: float = field(default=3.0, metadata={"min": 0.0, "unit": "N·m", "doc": "rms torque on Cδ"})
    band_hz: tuple[float, float] = field(default=(0.3, 4.0), metadata={"unit": "Hz", "doc": "band-pass (low, high)"})
    start_s: float = field(default=8.0, metadata={"min": 0.0, "unit": "s", "doc": "on from (ride time)"})
    stop_s: float = field(default=39.5, metadata={"unit": "s", "doc": "off at (ride time)"})
    ramp_s: float = field(default=0.5, metadata={"min": 0.0, "unit": "s", "doc": "raised-cosine ramp at each end"})
    seed: int = field(default=0, metadata={"doc": "seed of the Gaussian noise"})

    def __post_init__(self) -> None:
        configio.validate(self, f"{self.SECTION}.")

    def check(self, path: str) -> None:
        """The band is 0 < low < high, and the excitation outlasts its two ramps."""
        low, high = self.band_hz
        if not 0 < low < high:
            raise ConfigError(f"{path}.band_hz must satisfy 0 < low < high, got {self.band_hz}")
        if not self.stop_s - self.start_s > 2.0 * self.ramp_s:
            raise ConfigError(f"{path} must run longer than its two ramps, got {self.start_s:g}..{self.stop_s:g} s "
                              f"with ramp_s {self.ramp_s:g}")

    def to_dict(self) -> dict:
        """Plain JSON data (the ride log's ``htv.excitation`` record); :meth:`from_dict` reverses it."""
        return {**asdict(self), "band_hz": list(self.band_hz)}

    @classmethod
    def from_dict(cls, data: dict) -> "Excitation":
        """From :meth:`to_dict`'s form (missing keys take the defaults); ConfigError naming
        the key for an unknown key or a bad value (:func:`htv_ctrl.configio.from_dict`)."""
        return configio.from_dict(cls, data, f"{cls.SECTION}.")

    @property
    def window(self) -> tuple[float, float]:
        """(start_s, stop_s): the time window to identify from [s of ride time]."""
        return self.start_s, self.stop_s

    def torques(self, rate_hz: float) -> tuple[np.ndarray, np.ndarray]:
        """(e_θ, e_δ) [N·m] for cycles 0 … ⌈stop_s·rate⌉ at ``rate_hz`` [Hz] (zero after)."""
        if not 2.0 * self.band_hz[1] < rate_hz:
            raise ConfigError(f"excitation band up to {self.band_hz[1]:g} Hz is above the Nyquist frequency "
                              f"of {rate_hz / 2:g} Hz (half the {rate_hz:g} Hz control rate)")
        n = int(math.ceil(self.stop_s * rate_hz)) + 1
        t = np.arange(n) / rate_hz
        active = (t >= self.start_s) & (t <= self.stop_s)
        if self.ramp_s > 0:
            ramp = np.clip(np.minimum(t - self.start_s, self.stop_s - t) / self.ramp_s, 0.0, 1.0)
            envelope = 0.5 - 0.5 * np.cos(np.pi * ramp)
        else:
            envelope = active.astype(float)
        import scipy.signal  # here: scipy.signal takes 0.85 s to import, and every ride imports this module

        sos = scipy.signal.butter(2, self.band_hz, btype="bandpass", fs=rate_hz, output="sos")
        rng = np.random.default_rng(self.seed)
        out = []
        for rms in (self.pitch_torque_rms, self.yaw_torque_rms):
            noise = scipy.signal.sosfilt(sos, rng.standard_normal(n))
            out.append(noise * (rms / np.sqrt(np.mean(noise[active] ** 2))) * envelope)
        return out[0], out[1]


def identification_config(config: ControllerConfig) -> ControllerConfig:
    """``config`` for a ride with an :class:`Excitation`: the supervisor's gyro/tilt
    disagreement threshold raised to :data:`IDENTIFICATION_NIS_THRESHOLD` (never lowered)."""
    threshold = max(config.supervisor.nis_threshold, IDENTIFICATION_NIS_THRESHOLD)
    return config.with_settings([f"supervisor.nis_threshold={threshold!r}"])


class ExcitedPipeline:
    """The pipeline of ``config`` (:func:`identification_config`) and ``devices``, its
    commands carrying ``excitation``.

    While the supervisor is in normal riding (``RUNNING``; any intervention stops it),
    each cycle's H-bridge command gets the duties of the excitation torques,
    Δd_L = (e_θ + e_δ)/(2·C_stall), Δd_R = (e_θ − e_δ)/(2·C_stall), limited to the
    bridges' ±max_duty like every duty.  The controller does not see them: they are a
    known input beside its own, recorded in the command (and so in a ride log); such a
    log does not rerun bit for bit through a plain pipeline.  Pure, like the pipeline:
    the cycle's excitation is looked up by the controller's cycle count."""

    def __init__(self, config: ControllerConfig, excitation: Excitation, devices: DeviceSet = DeviceSet()) -> None:
        if not config.drive.stall_torque > 0:
            raise ConfigError("an excited ride needs drive.stall_torque > 0 to turn torque into duty")
        self.pipeline = Pipeline(identification_config(config), devices)
        self.config = self.pipeline.config
        self.devices = devices
        self.excitation = excitation
        e_theta, e_delta = excitation.torques(config.rate_hz)
        scale = 0.5 / config.drive.stall_torque
        self._left = ((e_theta + e_delta) * scale).tolist()
        self._right = ((e_theta - e_delta) * scale).tolist()
        self._limit = devices.hbridge.max_duty

    def initial_state(self, first: Sample | None = None) -> PipelineState:
        """The pipeline's state before the first cycle."""
        return self.pipeline.initial_state(first)

    def output(self, state: PipelineState, sample: Sample, samples_missed: int = 0, late_periods: int = 0,
               stop_request: int = 0) -> PipelineOutput:
        """The pipeline's output (Steps 1–4), the excitation added to the command's duties [1]."""
        out = self.pipeline.output(state, sample, samples_missed, late_periods, stop_request)
        k = state.controller.cycle
        if k >= len(self._left) or out.decision.mode != Mode.RUNNING:
            return out
        cmd, limit = out.command, self._limit
        left = max(-limit, min(limit, cmd.duty_left + self._left[k]))
        right = max(-limit, min(limit, cmd.duty_right + self._right[k]))
        return out._replace(command=cmd._replace(duty_left=left, duty_right=right))

    def advance(self, state: PipelineState, out: PipelineOutput) -> PipelineState:
        """The pipeline's Step 5."""
        return self.pipeline.advance(state, out)


def ride_pipeline(config: ControllerConfig, excitation=None, devices: DeviceSet = DeviceSet()):
    """The pipeline a ride runs: :class:`~replay.vehicle.pipeline.Pipeline`, or, with an ``excitation`` (an
    identification ride), :class:`ExcitedPipeline` carrying it."""
    if excitation is None:
        return Pipeline(config, devices)
    return ExcitedPipeline(config, excitation, devices)
