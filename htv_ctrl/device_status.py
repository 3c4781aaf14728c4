"""The microcontroller's status bits, sent with every sample (docs/protocol.md).

They live here, below both the HAL (:mod:`htv_hw.hal`, which re-exports them) and the
safety supervisor (:mod:`htv_ctrl.supervisor`, which answers each of them), so that
neither restates the other's numbers.
"""

from __future__ import annotations

import enum


class Status(enum.IntFlag):
    """Status bits the microcontroller sends with every sample."""

    ARMED = 0x01             # the H-bridges are enabled (by the host, or by the fallback)
    WATCHDOG_TRIPPED = 0x02  # no host message for the watchdog time (cleared by a COMMAND)
    ADC_OVERRUN = 0x04       # a conversion was missed; counts are the previous ones
    BROWNOUT = 0x08          # supply dipped below the microcontroller's threshold
    BRAKE = 0x10             # the H-bridges are in brake (both low sides on)
    FALLBACK = 0x20          # the microcontroller balances on its own law; host duties are ignored
    FALLBACK_DONE = 0x40     # its fallback ended (at rest, or on a fall): motors cut until ARM
