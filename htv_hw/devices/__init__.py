"""Device adapters: raw ADC codes → SI values with plausibility flags, and requested
duties → the H-bridge command.

One small module per device (:mod:`.adc`, :mod:`.gyro`, :mod:`.tilt`, :mod:`.pot`,
:mod:`.battery`, :mod:`.encoder`, :mod:`.hbridge`); :class:`DeviceSet` bundles all their parameters as
one value with a dict form, so a vehicle's calibration is written into its ride logs
and read back.

The parameter dataclasses are configuration sections of :mod:`htv_ctrl.configio`
(field metadata ``min``/``max``/``gt``/``unit``/``doc``, rules across fields in
``check(self, path)``), validated on construction under their dotted key
(``devices.gyro.…``).  Like :mod:`htv_ctrl.errors`, ``htv_ctrl.configio`` is generic
machinery at the lowest layer, so this package may import it.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, ClassVar

from htv_ctrl import configio
from htv_hw.devices.adc import AdcParams
from htv_hw.devices.battery import Battery, BatteryParams
from htv_hw.devices.calibration import Calibration, ZeroEstimate, with_zero
from htv_hw.devices.encoder import EncoderParams, Encoders, EncoderState
from htv_hw.devices.gyro import Gyro, GyroParams
from htv_hw.devices.hbridge import (BridgeOutput, BridgeState, DriveFlag, HBridge,
                                    HBridgeParams)
from htv_hw.devices.pot import Pot, PotParams
from htv_hw.devices.sensor import Reading, SensorFlag
from htv_hw.devices.tilt import Tilt, TiltParams

__all__ = [
    "AdcParams", "Battery", "BatteryParams", "BridgeOutput", "BridgeState",
    "Calibration", "DeviceSet", "DriveFlag", "EncoderParams", "EncoderState", "Encoders", "Gyro", "GyroParams", "HBridge",
    "HBridgeParams", "Pot", "PotParams", "Reading", "SensorFlag", "Tilt", "TiltParams",
    "ZeroEstimate", "with_zero",
]


@dataclass(frozen=True, slots=True)
class DeviceSet:
    """The parameters of every device on one vehicle (datasheet defaults plus its
    calibration); the ``devices`` section of a configuration."""

    SECTION: ClassVar[str] = "devices"

    adc: AdcParams = field(default_factory=AdcParams)
    gyro: GyroParams = field(default_factory=GyroParams)
    tilt: TiltParams = field(default_factory=TiltParams)
    pot: PotParams = field(default_factory=PotParams)
    battery: BatteryParams = field(default_factory=BatteryParams)
    hbridge: HBridgeParams = field(default_factory=HBridgeParams)
    encoder: EncoderParams = field(default_factory=EncoderParams)

    def __post_init__(self) -> None:
        configio.validate(self, f"{self.SECTION}.")

    def to_dict(self) -> dict[str, Any]:
        """Plain nested dict of numbers (JSON/TOML ready); :meth:`from_dict` reverses it."""
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any], legacy: bool = False) -> "DeviceSet":
        """Build from a dict as :meth:`to_dict` writes it; absent keys take their
        defaults.  Raises :class:`~htv_ctrl.errors.ConfigError` naming the key (e.g.
        ``devices.gyro.scale_v_per_rad_s must be > 0.0, got -1.0``) for an unknown key,
        a wrong type or a value out of range."""
        return configio.from_dict(cls, data, f"{cls.SECTION}.", legacy=legacy)
