"""The microcontroller's status bits, sent with every sample (docs/protocol.md).

They live here, below both the HAL (:mod:`htv_hw.hal`, which re-exports them) and the
safety supervisor (:mod:`htv_ctrl.supervisor`, which answers each of them), so that
neither restates the other's numbers.
"""

from __future__ import annotations

import enum


class Status(enum.IntFlag):
    """Status bits the microcontroller sends with every sample."""

    ARMED = 0x01             # the H-bridges are enabled
    WATCHDOG_TRIPPED = 0x02  # no command for the watchdog time: PWM forced off (or the fallback took over)
    ADC_OVERRUN = 0x04       # a conversion was missed; counts are the previous ones
    BROWNOUT = 0x08          # supply dipped below the microcontroller's threshold
    BRAKE = 0x10             # the H-bridges are in brake (both low sides on)
    FALLBACK = 0x20          # the microcontroller balances on its own law; host duties are ignored
    FALLBACK_DONE = 0x40     # its fallback brought the vehicle to rest and cut the motors
