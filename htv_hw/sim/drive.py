"""The simulated drive train: two geared 24 V DC motors on H-bridges fed by the battery.

Per wheel (paper §4.1.1: "two 24V DC servomotors with gearbox", "dual H-bridge
circuitry", "two 12-V sealed rechargeable lead-acid batteries in series"):

* armature voltage u = d·V_b for a signed duty d ∈ [−1, 1] (averaged PWM in
  continuous conduction), V_b the battery's terminal voltage;
* back-EMF e = k_e·N·ω_rel, ω_rel = φ̇ − θ̇ the wheel's speed relative to the chassis
  (the motor's stator is the chassis) [rad/s];
* quasi-static armature current i = (u − e)/R_a.  The electrical time constant
  L_a/R_a of such a motor is of order 1–2 ms (L_a ≈ 0.5 mH, assumption), shorter than
  the 5 ms sample period and two orders below the mechanical time constants (pitch
  ≈ 0.3 s, wheel speed ≈ 1 s), so the current follows the voltage within one sample
  and its dynamics would only make the integrator stiff;
* the driver's current limit |i| ≤ I_max (cycle-by-cycle chopping, in drive and brake);
* wheel torque C = N·k_t·η·i, with k_t = k_e (SI units), the motor's reaction −C on the
  chassis (see :mod:`htv_hw.sim.plant`);
* **brake**: both low sides on, the armature shorted (u = 0); **coast**: the bridge off,
  the armature open — current flows only through the free-wheel diodes back into the
  battery when |e| > V_b (diode drops neglected).

Which mode: a brake request brakes, armed or not; armed and no brake drives with the
duty (duty 0 applies 0 V, which a synchronous bridge does); disarmed and no brake
coasts.

The battery: open-circuit voltage falling linearly with the charge drawn, internal
resistance R_b, so V_b = V_oc − R_b·i_b with i_b = i_q + Σ d·i (the bridge passes the
armature current times its duty).  V_b and the currents are solved together in closed
form; where a motor is at its current limit its current is fixed and the rest solved
again.

Motor numbers (assumptions for a ~250 W, 24 V geared motor, chosen to meet the
project's specification: no-load wheel speed ≈ 25 rad/s at 24 V, stall torque at the
wheel well above 40 N·m, driver limit ≈ 30 A): N = 16, k = 0.06 V·s/rad at the motor
(0.96 V·s/rad at the wheel: 24 V / 0.96 = 25 rad/s), R_a = 0.30 Ω (stall 80 A at 24 V,
65 N·m at the wheel), η = 0.85 (one- or two-stage spur gearbox), I_max = 30 A
(24.5 N·m at the wheel).
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass

from htv_ctrl.errors import ConfigError

#: coulombs per ampere-hour
COULOMB_PER_AH = 3600.0


@dataclass(frozen=True, slots=True)
class MotorParams:
    """One motor with its gearbox and driver (all assumptions, see the module text).

    ``gear_ratio`` N [1]; ``motor_constant`` k = k_t = k_e at the motor shaft
    [N·m/A = V·s/rad]; ``armature_resistance`` R_a [Ω]; ``gear_efficiency`` η [1];
    ``current_limit`` the driver's I_max [A]."""

    gear_ratio: float = 16.0
    motor_constant: float = 0.06
    armature_resistance: float = 0.30
    gear_efficiency: float = 0.85
    current_limit: float = 30.0

    def __post_init__(self) -> None:
        for name in ("gear_ratio", "motor_constant", "armature_resistance", "current_limit"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"motor {name} must be > 0, got {getattr(self, name)}")
        if not 0 < self.gear_efficiency <= 1:
            raise ConfigError(f"motor gear_efficiency must be in (0, 1], got {self.gear_efficiency}")

    def no_load_speed(self, volts: float) -> float:
        """Wheel speed [rad/s] relative to the chassis at which the back-EMF equals
        ``volts`` [V] (no current, no torque)."""
        return volts / (self.motor_constant * self.gear_ratio)

    def stall_torque(self, volts: float) -> float:
        """Wheel torque [N·m] at standstill with ``volts`` [V] across the armature,
        without the driver's current limit."""
        return self.gear_ratio * self.motor_constant * self.gear_efficiency * volts / self.armature_resistance


@dataclass(frozen=True, slots=True)
class PackParams:
    """The battery pack: two 12 V sealed lead-acid batteries in series (paper).

    ``full_voltage`` / ``empty_voltage`` open-circuit voltage [V] at full charge and
    with the rated capacity drawn (2 × 12.8 V and 2 × 11.7 V: the usual SLA rest-voltage
    table, 100 % and ≈10 % charge; assumption); ``capacity_ah`` [A·h] (12: a 12 V
    12 A·h SLA of the size that fits a footplate; assumption); ``internal_resistance``
    [Ω] of the pack with wiring and fuse (2 × 15 mΩ + 20 mΩ; assumption);
    ``quiescent_current`` [A] drawn by the DSP board, sensors and drivers (0.5:
    assumption); ``initial_charge`` state of charge at the start [1]."""

    full_voltage: float = 25.6
    empty_voltage: float = 23.4
    capacity_ah: float = 12.0
    internal_resistance: float = 0.05
    quiescent_current: float = 0.5
    initial_charge: float = 1.0

    def __post_init__(self) -> None:
        if not 0 < self.empty_voltage < self.full_voltage:
            raise ConfigError(f"pack voltages must satisfy 0 < empty_voltage < full_voltage, "
                              f"got {self.empty_voltage} and {self.full_voltage}")
        for name in ("capacity_ah", "internal_resistance"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"pack {name} must be > 0, got {getattr(self, name)}")
        if not self.quiescent_current >= 0:
            raise ConfigError(f"pack quiescent_current must be >= 0, got {self.quiescent_current}")
        if not 0 <= self.initial_charge <= 1:
            raise ConfigError(f"pack initial_charge must be in [0, 1], got {self.initial_charge}")


class BridgeMode(enum.IntEnum):
    """What an H-bridge does with its motor."""

    DRIVE = 0  # armature voltage d·V_b
    BRAKE = 1  # armature shorted
    COAST = 2  # bridge off: open armature, free-wheel diodes only


LEFT, RIGHT = 0, 1
_COAST = int(BridgeMode.COAST)


class Drive:
    """Both motors and the pack; :meth:`wheel_torques` is the plant's torque source.

    After each call the currents [A], the battery current [A] and terminal voltage [V]
    of that evaluation are in :attr:`current_left`, :attr:`current_right`,
    :attr:`battery_current`, :attr:`battery_voltage`."""

    __slots__ = ("motor", "pack", "_ke", "_kt", "_ra", "_imax", "_rb", "_iq",
                 "_mode", "_duties", "_charge_drawn", "_capacity", "_v_full", "_v_span", "_v_source", "_ratio", "_inv_den",
                 "motor_factor", "current_left", "current_right", "battery_current",
                 "battery_voltage")

    def __init__(self, motor: MotorParams = MotorParams(), pack: PackParams = PackParams()) -> None:
        self.motor = motor
        self.pack = pack
        k_wheel = motor.motor_constant * motor.gear_ratio
        self._ke = [k_wheel, k_wheel]                        # V·s/rad at the wheel
        self._kt = [k_wheel * motor.gear_efficiency] * 2     # N·m/A at the wheel, with η
        self._ra = motor.armature_resistance
        self._imax = motor.current_limit
        self._rb = pack.internal_resistance
        self._iq = pack.quiescent_current
        self._capacity = pack.capacity_ah * COULOMB_PER_AH
        self._charge_drawn = (1.0 - pack.initial_charge) * self._capacity
        self._v_full = pack.full_voltage
        self._v_span = pack.full_voltage - pack.empty_voltage
        self._v_source = self.open_circuit_voltage - self._rb * self._iq  # V_oc − R_b i_q [V]
        self._ratio = self._rb / self._ra
        self._inv_den = 1.0
        self._mode = _COAST
        self._duties = (0.0, 0.0)
        self.motor_factor = [1.0, 1.0]
        self.current_left = self.current_right = 0.0
        self.battery_current = self._iq
        self.battery_voltage = self.open_circuit_voltage - self._rb * self._iq

    # -- commands ---------------------------------------------------------------------
    def command(self, duty_left: float, duty_right: float, brake: bool, armed: bool) -> None:
        """Set both bridges: brake if ``brake``; else drive with the duties [1] if
        ``armed``; else coast."""
        if brake:
            mode = BridgeMode.BRAKE
        elif armed:
            mode = BridgeMode.DRIVE
        else:
            mode = BridgeMode.COAST
        self._mode = int(mode)
        self._duties = (duty_left, duty_right) if mode == BridgeMode.DRIVE else (0.0, 0.0)
        d_l, d_r = self._duties
        self._inv_den = 1.0 / (1.0 + self._ratio * (d_l * d_l + d_r * d_r))

    @property
    def mode(self) -> int:
        """What the bridges do now: a :class:`BridgeMode` value (both bridges alike)."""
        return self._mode

    @property
    def duties(self) -> tuple[float, float]:
        """(left, right) duties [1] the bridges apply now (0, 0 unless driving)."""
        return self._duties

    def set_motor_factor(self, side: int, factor: float) -> None:
        """Scale the motor constant (k_t and k_e together: a weakened field) of
        ``side`` (:data:`LEFT`/:data:`RIGHT`) to ``factor`` [1] × nominal."""
        if not factor > 0:
            raise ConfigError(f"motor factor must be > 0, got {factor}")
        if factor == self.motor_factor[side]:
            return
        self.motor_factor[side] = factor
        k_wheel = self.motor.motor_constant * self.motor.gear_ratio * factor
        self._ke[side] = k_wheel
        self._kt[side] = k_wheel * self.motor.gear_efficiency

    # -- the battery ------------------------------------------------------------------
    @property
    def open_circuit_voltage(self) -> float:
        """V_oc [V]: linear in the charge drawn, full → empty over the capacity."""
        return self._v_full - self._v_span * self._charge_drawn / self._capacity

    @property
    def state_of_charge(self) -> float:
        """Fraction of the rated capacity left [1] (negative past the rating)."""
        return 1.0 - self._charge_drawn / self._capacity

    def draw(self, dt: float) -> None:
        """Take :attr:`battery_current` for ``dt`` [s] from the pack."""
        self._charge_drawn += self.battery_current * dt
        self._v_source = self.open_circuit_voltage - self._rb * self._iq

    # -- the hot path -----------------------------------------------------------------
    def wheel_torques(self, omega_rel_left: float, omega_rel_right: float) -> tuple[float, float]:
        """(C_L, C_R) [N·m] for wheel speeds relative to the chassis [rad/s].

        Solves V_b = V_oc − R_b·(i_q + Σ d_k i_k), i_k = (d_k V_b − e_k)/R_a over the
        connected motors in closed form; a motor beyond I_max is held at ±I_max and the
        others solved again (:meth:`_solve`)."""
        e_l = self._ke[0] * omega_rel_left
        e_r = self._ke[1] * omega_rel_right
        if self._mode != _COAST:
            d_l, d_r = self._duties
            v_b = (self._v_source + self._ratio * (d_l * e_l + d_r * e_r)) * self._inv_den
            ra = self._ra
            i_l = (d_l * v_b - e_l) / ra
            i_r = (d_r * v_b - e_r) / ra
            imax = self._imax
            if -imax <= i_l <= imax and -imax <= i_r <= imax:
                self.current_left = i_l
                self.current_right = i_r
                self.battery_current = self._iq + d_l * i_l + d_r * i_r
                self.battery_voltage = v_b
                return self._kt[0] * i_l, self._kt[1] * i_r
        return self._solve(e_l, e_r)

    def _solve(self, e_l: float, e_r: float) -> tuple[float, float]:
        """The general case of :meth:`wheel_torques` for back-EMFs ``e_l``, ``e_r`` [V]:
        coasting (a motor conducts only through the diodes, when |e| > V_b) or a
        motor at the current limit."""
        limitable = self._mode != _COAST
        if limitable:
            open_l = open_r = False
            d_l, d_r = self._duties
        else:
            v_prev = self.battery_voltage
            open_l, open_r = abs(e_l) <= v_prev, abs(e_r) <= v_prev
            d_l, d_r = math.copysign(1.0, e_l), math.copysign(1.0, e_r)
        ra, rb, imax, ratio = self._ra, self._rb, self._imax, self._ratio
        held_l = held_r = None  # currents held at the limit [A]
        for _ in range(3):
            num = self._v_source
            den = 1.0
            if not open_l:
                if held_l is None:
                    num += ratio * d_l * e_l
                    den += ratio * d_l * d_l
                else:
                    num -= rb * d_l * held_l
            if not open_r:
                if held_r is None:
                    num += ratio * d_r * e_r
                    den += ratio * d_r * d_r
                else:
                    num -= rb * d_r * held_r
            v_b = num / den
            i_l = 0.0 if open_l else held_l if held_l is not None else (d_l * v_b - e_l) / ra
            i_r = 0.0 if open_r else held_r if held_r is not None else (d_r * v_b - e_r) / ra
            if not limitable or (-imax <= i_l <= imax and -imax <= i_r <= imax):
                break
            if not -imax <= i_l <= imax:
                held_l = math.copysign(imax, i_l)
            if not -imax <= i_r <= imax:
                held_r = math.copysign(imax, i_r)
        self.current_left = i_l
        self.current_right = i_r
        self.battery_current = self._iq + (0.0 if open_l else d_l * i_l) + (0.0 if open_r else d_r * i_r)
        self.battery_voltage = v_b
        return self._kt[0] * i_l, self._kt[1] * i_r
