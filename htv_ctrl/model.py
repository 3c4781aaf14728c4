"""Vehicle model: Table 1's physical parameters → the linearised model of eq (1).

The symbols are the paper's Table 1 (SI units throughout):

========  ==========================================================  =========
symbol    meaning                                                     unit
========  ==========================================================  =========
M_R       mass of one wheel (with tyre and the rotating gear train)   kg
J_R       inertia of one wheel about its axle (rotor reflected in)     kg·m²
M_P       mass of the chassis *with the rider*                         kg
J_Ptheta  pitch inertia of chassis + rider about their common CG       kg·m²
J_Pdelta  yaw inertia of chassis + rider about the vertical axis       kg·m²
R         wheel radius                                                 m
D         lateral distance between the wheels' contact patches         m
L         height of the chassis + rider CG above the wheel axle        m
b_v       viscous friction of wheel motion, per wheel (f_v = b_v·v)    N·s/m
b_delta   viscous friction of vehicle rotation about the vertical      N·m·s/rad
mu_c      Coulomb friction per wheel, f_c = mu_c·sign(v) (§2)           N
g         gravitational acceleration                                  m/s²
========  ==========================================================  =========

Table 1 swaps the axis names of J_Pθ and J_Pδ; here J_Ptheta is the pitch inertia and
J_Pdelta the yaw inertia, as the formulas of (1) require.

Two linearisations are provided:

* :func:`linearise` — eq (1) derived exactly from the rigid-body model (chassis + rider
  as one pendulum on two wheels rolling without slip, the model the simulator integrates).
  It uses the paper's auxiliaries p, α, β, γ and adds the one the printed formulas drop,
  the mass ``a`` of everything that translates with the axle.  It has one entry the
  paper's matrix lacks: A42 (wheel friction couples into pitch).
* :func:`printed_linearisation` — the formulas of (1) exactly as the paper prints them
  (Grasser et al. 2002), with the garbling repaired (β uses J_Pθ, not J_Pδ; B2 as in
  JOE).  They are the *fixed-axle* limit of the exact ones (``a`` → ∞): A43 = g/β and
  B4 = −1/(M_P·L·β).  Table 2's A43 = 7, B4 = −0.0102 are of this kind.  For the
  vehicle of :data:`NOMINAL_RIDER_KG` the exact B4 is about six times larger in magnitude
  and A43 about 60 % larger; the exact form is right (the simulator's numerical
  linearisation equals it), the printed one neglects the recoil of the wheel base.
  docs/model.md shows both with the numbers.

The yaw formulas (A66, B6 through p) are the same in both and are exact.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from htv_ctrl import configio
from htv_ctrl.errors import ConfigError

G = 9.80665  # standard gravity [m/s²]


@dataclass(frozen=True, slots=True)
class VehicleParams:
    """Table 1's physical parameters (SI); see the module docstring for each symbol."""

    M_R: float
    J_R: float
    M_P: float
    J_Ptheta: float
    J_Pdelta: float
    R: float
    D: float
    L: float
    b_v: float
    b_delta: float
    mu_c: float
    g: float = G

    def __post_init__(self) -> None:
        for name in ("M_R", "J_R", "M_P", "J_Ptheta", "J_Pdelta", "R", "D", "L", "g"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"vehicle parameter {name} must be > 0, got {getattr(self, name)}")
        for name in ("b_v", "b_delta", "mu_c"):
            if getattr(self, name) < 0:
                raise ConfigError(f"vehicle parameter {name} must be >= 0, got {getattr(self, name)}")

    # -- the paper's auxiliaries, below eq (1) ---------------------------------------
    @property
    def p(self) -> float:
        """p = 1 + D²(J_R + M_R R²)/(2 J_Pδ R²): yaw inertia factor (wheels included)."""
        return 1.0 + self.D ** 2 * (self.J_R + self.M_R * self.R ** 2) / (2.0 * self.J_Pdelta * self.R ** 2)

    @property
    def alpha(self) -> float:
        """α = M_R R²/J_R + 1: a wheel's translational + rotational inertia over J_R/R²."""
        return self.M_R * self.R ** 2 / self.J_R + 1.0

    @property
    def beta(self) -> float:
        """β = J_Pθ/(M_P L) + L [m]: chassis inertia about the axle over M_P·L.

        The paper prints J_Pδ here; only the pitch inertia makes β a length that enters
        the pitch equations (Grasser et al. 2002)."""
        return self.J_Ptheta / (self.M_P * self.L) + self.L

    @property
    def gamma(self) -> float:
        """γ = L·M_P·g [N·m/rad]: the gravity torque per radian of pitch."""
        return self.L * self.M_P * self.g

    @property
    def translating_mass(self) -> float:
        """a = M_P + 2·J_R·α/R² [kg]: the mass the wheel torque accelerates with the axle
        (chassis, both wheels, and their rotational inertia seen at the contact patch)."""
        return self.M_P + 2.0 * self.J_R * self.alpha / self.R ** 2

    @property
    def yaw_inertia(self) -> float:
        """J_Pδ·p [kg·m²]: yaw inertia of the whole vehicle about the vertical axis."""
        return self.J_Pdelta * self.p


@dataclass(frozen=True, slots=True)
class LinearModel:
    """ẋ = A x + B [C_L, C_R]ᵀ (+ f), x = [x_RM, v_RM, θP, ωP, δ, δ̇] — eq (1)."""

    A: np.ndarray
    B: np.ndarray

    @property
    def pitch(self) -> "PlantChannel":
        """The simplified pitch model (5): ω̇P = A43 θP + B4 Cθ (input Cθ = C_L + C_R)."""
        return PlantChannel(a_pos=float(self.A[3, 2]), a_vel=float(self.A[3, 3]), b=float(self.B[3, 0]))

    @property
    def yaw(self) -> "PlantChannel":
        """The yaw subsystem (4): δ̈ = A66 δ̇ + B6 Cδ (input Cδ = C_L − C_R)."""
        return PlantChannel(a_pos=float(self.A[5, 4]), a_vel=float(self.A[5, 5]), b=float(self.B[5, 0]))

    def wheeled_pendulum(self) -> tuple[np.ndarray, np.ndarray]:
        """Subsystem (3): the 4×4 A and 4×1 B of [x_RM, v_RM, θP, ωP] with input Cθ."""
        return self.A[:4, :4].copy(), self.B[:4, :1].copy()

    def steady_speed(self, theta_p: float) -> float:
        """v_RMss [m/s] at which the vehicle holds a constant pitch θP [rad] (§2).

        Solves v̇ = ω̇ = 0 of (3) for (v, Cθ).  With A42 = 0 this is the paper's
        v_RMss = (A43 B2 − B4 A23) θP / (A22 B4)."""
        A, B = self.A, self.B
        lhs = np.array([[A[1, 1], B[1, 0]], [A[3, 1], B[3, 0]]])
        rhs = -np.array([A[1, 2], A[3, 2]]) * theta_p
        v, _ = np.linalg.solve(lhs, rhs)
        return float(v)


@dataclass(frozen=True, slots=True)
class PlantChannel:
    """One second-order channel ẍ = a_pos·x + a_vel·ẋ + b·u.

    Pitch (5): a_pos = A43, a_vel = 0, b = B4.  Yaw (4): a_pos = 0, a_vel = A66, b = B6.
    """

    a_pos: float
    a_vel: float
    b: float

    def matrices(self) -> tuple[np.ndarray, np.ndarray]:
        """(A, B) of the channel in state-space form, x = [x, ẋ]."""
        return (np.array([[0.0, 1.0], [self.a_pos, self.a_vel]]), np.array([[0.0], [self.b]]))


def _assemble(A22, A23, A42, A43, A66, B2, B4, B6) -> LinearModel:
    A = np.zeros((6, 6))
    A[0, 1] = A[2, 3] = A[4, 5] = 1.0
    A[1, 1], A[1, 2] = A22, A23
    A[3, 1], A[3, 2] = A42, A43
    A[5, 5] = A66
    B = np.zeros((6, 2))
    B[1] = (B2, B2)
    B[3] = (B4, B4)
    B[5] = (B6, -B6)
    return LinearModel(A, B)


def _yaw_terms(v: VehicleParams) -> tuple[float, float]:
    """A66 = −(D² b_v + 2 b_δ)/(2 J_Pδ p), B6 = B61 = −B62 = D/(2 p J_Pδ R) — eq (1)."""
    A66 = -(v.D ** 2 * v.b_v + 2.0 * v.b_delta) / (2.0 * v.J_Pdelta * v.p)
    B6 = v.D / (2.0 * v.p * v.J_Pdelta * v.R)
    return A66, B6


def linearise(v: VehicleParams) -> LinearModel:
    """Eq (1), exact for the rigid-body model at upright (x_RM = θP = δ = 0, at rest).

    With a = M_P + 2 J_R α / R² (translating mass), M_P L β (chassis inertia about the
    axle) and Δ = M_P L (a β − M_P L) the determinant of the pitch/forward mass matrix:

        A22 = −2 b_v M_P L β / Δ         A23 = −M_P L γ / Δ
        A42 = 2 b_v M_P L / Δ            A43 = a γ / Δ = g / (β − M_P L / a)
        B2  = (M_P L β / R + M_P L) / Δ  B4  = −(a + M_P L / R) / Δ

    (B2, B4 per unit of Cθ = C_L + C_R, so B21 = B22 = B2, B41 = B42 = B4.)  Yaw as printed.
    """
    a = v.translating_mass
    mpl = v.M_P * v.L
    c = mpl * v.beta
    det = mpl * (a * v.beta - mpl)
    A66, B6 = _yaw_terms(v)
    return _assemble(
        A22=-2.0 * v.b_v * c / det,
        A23=-mpl * v.gamma / det,
        A42=2.0 * v.b_v * mpl / det,
        A43=a * v.gamma / det,
        A66=A66,
        B2=(c / v.R + mpl) / det,
        B4=-(a + mpl / v.R) / det,
        B6=B6,
    )


def printed_linearisation(v: VehicleParams) -> LinearModel:
    """Eq (1) with the formulas exactly as the paper prints them (fixed-axle form).

    A22 = −R² b_v/(J_R α), A23 = −R² γ/(2 J_R α β), A43 = (γ/J_Pθ)(1 − L/β),
    B2 = R/(2 J_R)·[1/α + R/(α β)], B4 = (1/J_Pθ)(L/β − 1); yaw as :func:`linearise`.
    Kept to show how far the printed model is from the exact one (docs/model.md)."""
    A66, B6 = _yaw_terms(v)
    return _assemble(
        A22=-v.R ** 2 * v.b_v / (v.J_R * v.alpha),
        A23=-v.R ** 2 * v.gamma / (2.0 * v.J_R * v.alpha * v.beta),
        A42=0.0,
        A43=v.gamma / v.J_Ptheta * (1.0 - v.L / v.beta),
        A66=A66,
        B2=v.R / (2.0 * v.J_R) * (1.0 / v.alpha + v.R / (v.alpha * v.beta)),
        B4=(v.L / v.beta - 1.0) / v.J_Ptheta,
        B6=B6,
    )


# -- decoupling, eq (2) -----------------------------------------------------------
def decouple(c_theta: float, c_delta: float) -> tuple[float, float]:
    """Eq (2): C_L = 0.5 Cθ + 0.5 Cδ, C_R = 0.5 Cθ − 0.5 Cδ [N·m]."""
    return 0.5 * c_theta + 0.5 * c_delta, 0.5 * c_theta - 0.5 * c_delta


def recouple(c_left: float, c_right: float) -> tuple[float, float]:
    """Inverse of (2): Cθ = C_L + C_R, Cδ = C_L − C_R [N·m]."""
    return c_left + c_right, c_left - c_right


# -- presets ------------------------------------------------------------------------
#: Table 2 of the paper: the plant of the simulations of §4.2.
TABLE2_PITCH = PlantChannel(a_pos=7.0, a_vel=0.0, b=-0.0102)
TABLE2_YAW = PlantChannel(a_pos=0.0, a_vel=-0.04, b=0.57)


@dataclass(frozen=True, slots=True)
class Chassis:
    """The vehicle without its rider (a vehicle like the paper's §4.1.1).

    Sources: R — the paper's 16-inch tyres (0.4064 m diameter).  Everything else is an
    assumption for a lab-built vehicle of this class (two 24 V geared DC motors, two
    12 V sealed lead-acid batteries in the footplate, a steel frame and handlebar):
    body_mass 30 kg (batteries 2 × 6 kg, motors with gearboxes 2 × 5 kg, frame 8 kg);
    its CG 0.08 m below the axle (batteries low); footplate 0.111 m below the axle;
    wheel mass 4 kg and J_R = 0.13 kg·m² (0.6·M_R·R² for a stamped steel wheel with
    tyre, plus a 24 V motor rotor of ~1e-4 kg·m² through a ~17:1 gearbox); track D from
    the yaw gain B6 = 0.57 of Table 2; b_v, b_delta from A66 = −0.04 of Table 2; mu_c
    for pneumatic tyres on smooth floor (rolling-resistance coefficient ~0.012).
    """

    body_mass: float = 30.0
    body_cg_height: float = -0.08
    body_pitch_inertia: float = 1.2
    body_yaw_inertia: float = 0.55
    footplate_height: float = -0.1110
    wheel_mass: float = 4.0
    wheel_inertia: float = 0.13
    wheel_radius: float = 0.2032
    track: float = 0.60
    b_v: float = 0.3
    b_delta: float = 0.0495
    rolling_resistance: float = 0.012


@dataclass(frozen=True, slots=True)
class Rider:
    """A rider standing upright on the footplate: mass [kg] and height [m].

    Anthropometric shape (assumptions, fitted once to Table 2 for the 85 kg rider):
    CG at 0.55·height above the soles; pitch radius of gyration about the CG
    ``pitch_gyration``·height; yaw radius of gyration ``yaw_gyration``·height.
    The bounds (checked when a rider is read from a file, :func:`load_rider`) are those
    of an adult standing upright.
    """

    mass: float = field(metadata=configio.bounds(20.0, 200.0, "kg", "rider mass"))
    height: float = field(metadata=configio.bounds(1.0, 2.3, "m", "rider height"))
    name: str = ""
    pitch_gyration: float = field(default=0.3667, metadata=configio.bounds(
        0.15, 0.6, "1", "pitch radius of gyration about the CG, as a fraction of the height"))
    yaw_gyration: float = field(default=0.0538, metadata=configio.bounds(
        0.02, 0.3, "1", "yaw radius of gyration, as a fraction of the height"))


#: The riders of §4: 85 kg and 60 kg (text), 87 kg / 185 cm (Figs 11 and 13).
RIDERS: dict[str, Rider] = {
    "60": Rider(60.0, 1.65, "60 kg rider (§4)"),
    "85": Rider(85.0, 1.75, "85 kg rider (§4), the nominal one"),
    "87": Rider(87.0, 1.85, "87 kg / 185 cm rider (Figs 11, 13)"),
}
NOMINAL_RIDER_KG = "85"


def vehicle_params(rider: Rider, chassis: Chassis = Chassis(), g: float = G) -> VehicleParams:
    """Table 1's parameters for ``rider`` standing on ``chassis``.

    M_P, L and J_Pθ combine rider and body by the parallel-axis theorem; J_Pδ likewise
    about the vertical axis through the axle midpoint."""
    rider_cg = chassis.footplate_height + 0.55 * rider.height
    m_p = rider.mass + chassis.body_mass
    cg = (rider.mass * rider_cg + chassis.body_mass * chassis.body_cg_height) / m_p
    j_pitch = (rider.mass * (rider.pitch_gyration * rider.height) ** 2 + rider.mass * (rider_cg - cg) ** 2
               + chassis.body_pitch_inertia + chassis.body_mass * (chassis.body_cg_height - cg) ** 2)
    j_yaw = rider.mass * (rider.yaw_gyration * rider.height) ** 2 + chassis.body_yaw_inertia
    return VehicleParams(
        M_R=chassis.wheel_mass, J_R=chassis.wheel_inertia, M_P=m_p, J_Ptheta=j_pitch, J_Pdelta=j_yaw,
        R=chassis.wheel_radius, D=chassis.track, L=cg, b_v=chassis.b_v, b_delta=chassis.b_delta,
        mu_c=chassis.rolling_resistance * (m_p + 2 * chassis.wheel_mass) * g / 2.0, g=g,
    )


def rider_preset(name: str) -> Rider:
    """The rider preset named by its mass in kg ("60", "85", "87")."""
    key = name.removesuffix("kg").strip()
    try:
        return RIDERS[key]
    except KeyError:
        raise ConfigError(f"unknown rider preset {name!r}: expected one of {', '.join(RIDERS)}") from None


def natural_frequency(channel: PlantChannel) -> float:
    """√A43 [rad/s] for pitch: the open-loop unstable pole of (5) (0 if stable)."""
    return math.sqrt(channel.a_pos) if channel.a_pos > 0 else 0.0


def wheel_drive_inertia(model: LinearModel, wheel_radius: float) -> float:
    """J [kg·m²] such that a torque C_L on one wheel gives it the angular acceleration
    C_L/J relative to the chassis, on ``model`` at upright and at rest.

    The relative wheel speed is v/R − ωP, so its response to Cθ = 2·C_L (pure pitch
    drive) is (B2/R − B4)·2·C_L.  This is the value we give J_L and J_R of (34)/(35),
    which the paper calls the motor inertias and leaves open."""
    return float(1.0 / (2.0 * (model.B[1, 0] / wheel_radius - model.B[3, 0])))


def check_rider(rider: Rider, where: str = "rider") -> Rider:
    """``rider`` if every field is within its bounds (mass 20–200 kg, height 1.0–2.3 m,
    the radii of gyration: :class:`Rider`'s field metadata); else ConfigError naming
    ``where``."""
    try:
        configio.validate(rider)
    except ConfigError as err:
        raise ConfigError(f"{where}: {err}") from None
    return rider


def rider_of(mass: float, height: float) -> Rider:
    """The rider of ``mass`` [kg] and ``height`` [m] with the anthropometric shape of
    :class:`Rider` (checked by :func:`check_rider`), named like "85 kg, 1.75 m"."""
    return check_rider(Rider(float(mass), float(height), f"{mass:g} kg, {height:g} m"))


def load_rider(path: str) -> Rider:
    """A rider from a TOML file with ``mass`` [kg] and ``height`` [m] (and optionally
    ``name``, ``pitch_gyration``, ``yaw_gyration``)."""
    try:
        return configio.load_toml(Rider, path)   # the field bounds are checked as it is read
    except ConfigError as err:
        raise ConfigError(f"rider file {path}: {err}") from None
