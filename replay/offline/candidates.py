"""Many candidate gain sets over one channel's inputs at once: the vectorised closed loop.

One channel's linear plant — pitch (5)/(3) θ̈P = A43·θP + B4·(Cθ + f̄), yaw (4)
δ̈ = A66·δ̇ + B6·(Cδ + f̄) — under the adaptive robust regulator of §4.3, for
``n`` candidates at once, every state an array of shape (n,):

* the control (30)/(32): u(k) = −K̂P·e(k) − K̂D·ė(k) + u_s(k), e = x − r, ė the
  sampled ẋ (``derivative="filtered"``) or the backward difference;
* the robust term u_s = −K·tanh((a + b·t)·s) (28)/(29), −K·sgn(s) (14)/(24) or off, with
  s = P12·e + P22·ė;
* the trapezoidal adaptation (33) of K̂P, K̂D and the same rule for K, (13)/(16),
  (23)/(26), with the optional projection, leakage and dead-zone of
  :class:`~htv_ctrl.adaptive.AdaptiveRegulator`;
* the plant advanced exactly over each period by its zero-order hold
  (:func:`~htv_ctrl.closedloop.zero_order_hold`) with input u(k) + f̄(k).

It is the same recursion as :func:`htv_ctrl.closedloop.simulate_digital` with one
:class:`~htv_ctrl.adaptive.AdaptiveRegulator` per candidate (the tests hold them equal
to 1e-9), written with in-place numpy operations on cache-sized chunks of candidates.
There is no torque saturation in the loop, as in the scalar path: the peaks of |e| and
|u| are returned, and a candidate that needs more than the drive delivers is rejected by
the caller (:mod:`replay.offline.tune`) rather than simulated saturating.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np

from htv_ctrl.adaptive import AdaptiveRegulator, lyapunov_p_closed_form, model_matching_gains
from htv_ctrl.closedloop import zero_order_hold
from htv_ctrl.config import ControllerConfig
from htv_ctrl.controller import build_regulator
from htv_ctrl.errors import ConfigError
from htv_ctrl.model import PlantChannel

#: candidates simulated together: about 36 float arrays of this length are touched per
#: step (2.4 MB, the size of a core's L2 cache); measured faster than 2048 or 4096 and as
#: fast as 16 384 (docs/tuning.md)
CHUNK = 8192
DERIVATIVES = ("filtered", "difference")


@dataclass(frozen=True, eq=False)
class ChannelInputs:
    """What drives one channel's closed loop, the same for every candidate.

    ``plant`` the channel simulated (the identified one); ``period_s`` T [s];
    ``disturbance`` f̄(k) [N·m] and ``reference`` r(k) [rad], one value per step
    (float arrays of equal length); ``x0`` (x, ẋ) at step 0 [rad, rad/s]."""

    plant: PlantChannel
    period_s: float
    disturbance: np.ndarray
    reference: np.ndarray
    x0: tuple[float, float]

    def __post_init__(self) -> None:
        d = np.asarray(self.disturbance, dtype=float)
        r = np.asarray(self.reference, dtype=float)
        if d.ndim != 1 or d.shape != r.shape or d.size < 2:
            raise ConfigError(f"candidate inputs: disturbance and reference must be 1-D of equal length >= 2, "
                              f"got shapes {d.shape} and {r.shape}")
        if not (self.period_s > 0 and np.all(np.isfinite(d)) and np.all(np.isfinite(r))):
            raise ConfigError("candidate inputs: period must be > 0 and every input finite")
        object.__setattr__(self, "disturbance", d)
        object.__setattr__(self, "reference", r)

    @property
    def steps(self) -> int:
        """Number of control cycles simulated."""
        return self.disturbance.size


@dataclass(frozen=True, eq=False)
class Candidates:
    """``n`` regulators of one channel that differ in ``omega_n`` ωn [rad/s], ``xi`` ξ,
    ``gamma`` (γ1 or γ3) and ``gamma_robust`` (γ2 or γ4), arrays (n,); everything else is
    the ``template`` regulator's (design plant, robust mode, tanh a, b and cap, K(0),
    projection, leakage, dead-zone).  The initial K̂P (K̂D) is each candidate's
    model-matching gain (8) on the template's plant when ``kp_matched`` (``kd_matched``),
    else the template's.  ``derivative`` as in :func:`~htv_ctrl.closedloop.simulate_digital`."""

    template: AdaptiveRegulator
    omega_n: np.ndarray
    xi: np.ndarray
    gamma: np.ndarray
    gamma_robust: np.ndarray
    kp_matched: bool = True
    kd_matched: bool = True
    derivative: str = "filtered"

    def __post_init__(self) -> None:
        arrays = [np.atleast_1d(np.asarray(getattr(self, k), dtype=float))
                  for k in ("omega_n", "xi", "gamma", "gamma_robust")]
        n = max(a.size for a in arrays)
        for key, a in zip(("omega_n", "xi", "gamma", "gamma_robust"), arrays):
            if a.ndim != 1 or a.size not in (1, n):
                raise ConfigError(f"candidates: {key} must be 1-D of length {n}, got shape {a.shape}")
            object.__setattr__(self, key, np.broadcast_to(a, (n,)).copy())
        if not (np.all(self.omega_n > 0) and np.all(self.xi > 0)):
            raise ConfigError("candidates: omega_n and xi must be > 0")
        sign = 1.0 if self.template.plant.b > 0 else -1.0   # Theorems 1 and 2: γ, γ_r take the sign of b
        if np.any(self.gamma * sign < 0) or np.any(self.gamma_robust * sign < 0):
            raise ConfigError(f"candidates: {self.template.channel} gamma and gamma_robust must have the sign of b")
        if self.derivative not in DERIVATIVES:
            raise ConfigError(f"candidates: derivative must be one of {', '.join(DERIVATIVES)}, got "
                              f"{self.derivative!r}")

    @classmethod
    def from_config(cls, channel: str, config: ControllerConfig, omega_n, xi, gamma, gamma_robust,
                    design_plant: PlantChannel | None = None) -> "Candidates":
        """Candidates around ``config``'s adaptive regulator of ``channel`` (the regulator
        the controller builds, :func:`~htv_ctrl.controller.build_regulator`), its nominal
        plant replaced by ``design_plant`` when given."""
        if config.regulator != "adaptive":
            raise ConfigError(f"candidates need regulator = \"adaptive\", got {config.regulator!r}")
        cfg = getattr(config, channel)
        if design_plant is not None:   # RegulatorConfig has no cross-field rules; the regulator checks the signs
            cfg = replace(cfg, a_pos=design_plant.a_pos, a_vel=design_plant.a_vel, b=design_plant.b)
        template = build_regulator(channel, cfg, config)
        return cls(template, omega_n, xi, gamma, gamma_robust, cfg.kp_init == "matched", cfg.kd_init == "matched",
                   cfg.derivative)

    def __len__(self) -> int:
        return self.omega_n.size

    def initial_gains(self) -> tuple[np.ndarray, np.ndarray]:
        """(K̂P(0), K̂D(0)) per candidate."""
        kp0, kd0 = model_matching_gains(self.template.plant, self.omega_n, self.xi)
        n = len(self)
        return (kp0 if self.kp_matched else np.full(n, self.template.kp_init),
                kd0 if self.kd_matched else np.full(n, self.template.kd_init))

    def regulator(self, i: int) -> AdaptiveRegulator:
        """Candidate ``i`` as a scalar :class:`~htv_ctrl.adaptive.AdaptiveRegulator`: the
        template with the candidate's ωn, ξ, γ, γ_r and initial gains."""
        t = self.template
        omega_n, xi = float(self.omega_n[i]), float(self.xi[i])
        kp0, kd0 = model_matching_gains(t.plant, omega_n, xi)
        return replace(t, omega_n=omega_n, xi=xi, gamma=float(self.gamma[i]), gamma_robust=float(self.gamma_robust[i]),
                       kp_init=kp0 if self.kp_matched else t.kp_init, kd_init=kd0 if self.kd_matched else t.kd_init)

    def subset(self, sl: slice) -> "Candidates":
        """The candidates ``sl`` (a chunk)."""
        return Candidates(self.template, self.omega_n[sl], self.xi[sl], self.gamma[sl], self.gamma_robust[sl],
                          self.kp_matched, self.kd_matched, self.derivative)


@dataclass(frozen=True, eq=False)
class CandidateRun:
    """Per candidate (arrays (n,)): ``iae`` ∫|e| dt [rad·s] and ``effort`` ∫u² dt
    [N²·m²·s] (trapezoidal over the steps, as
    :func:`htv_ctrl.metrics.iae` and :func:`~htv_ctrl.metrics.control_effort`),
    ``peak_abs_e`` max |e| [rad] (max |x| when r = 0), ``peak_abs_u`` max |u| [N·m], the
    gains after the last step ``kp``, ``kd``, ``k_robust``, and
    ``finite`` (no overflow).  With ``record``: per step and candidate (steps, n) arrays
    ``x_rec``, ``xdot_rec``, ``u_rec``, ``kp_rec``, ``kd_rec``, ``k_rec`` (the gains
    used at that step), else None."""

    iae: np.ndarray
    effort: np.ndarray
    peak_abs_e: np.ndarray
    peak_abs_u: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    k_robust: np.ndarray
    finite: np.ndarray
    x_rec: np.ndarray | None = None
    xdot_rec: np.ndarray | None = None
    u_rec: np.ndarray | None = None
    kp_rec: np.ndarray | None = None
    kd_rec: np.ndarray | None = None
    k_rec: np.ndarray | None = None


_RUN_FIELDS = ("iae", "effort", "peak_abs_e", "peak_abs_u", "kp", "kd", "k_robust", "finite")
_REC_FIELDS = ("x_rec", "xdot_rec", "u_rec", "kp_rec", "kd_rec", "k_rec")


def simulate(candidates: Candidates, inputs: ChannelInputs, record: bool = False, chunk: int = CHUNK) -> CandidateRun:
    """Every candidate's closed loop over ``inputs`` (see the module docstring), in
    chunks of ``chunk`` candidates; ``record`` keeps the trajectories (memory: 6 × steps
    × n floats)."""
    if chunk < 1:
        raise ConfigError(f"candidate chunk must be >= 1, got {chunk}")
    parts = [_simulate_chunk(candidates.subset(slice(i, i + chunk)), inputs, record)
             for i in range(0, len(candidates), chunk)]
    out = {f: np.concatenate([p[f] for p in parts]) for f in _RUN_FIELDS}
    if record:
        out.update({f: np.concatenate([p[f] for p in parts], axis=1) for f in _REC_FIELDS})
    return CandidateRun(**out)


def _simulate_chunk(c: Candidates, inputs: ChannelInputs, record: bool) -> dict:
    """One chunk: the recursion of :func:`~htv_ctrl.closedloop.simulate_digital` with
    (n,)-shaped states, in preallocated buffers whose row views are made once:

    * B = [K, K̂D, K̂P, P22, P12]: the gains G = B[:3] and the per-candidate constants;
    * X = [ẋ, x, u + f̄] (two, swapped each step): the plant and its held input;
    * E = [ė, e]: what the regulator sees — rows of X itself when r ≡ 0 and ė = ẋ;
    * VS = [v, s]: v = −u and the switching function;
    * R = h·[γ_r·|s|, γ·ė·s, γ·e·s] (two, swapped): the rates of (16), (13) × T/2.
    The orders make every operand contiguous."""
    reg, n, T = c.template, len(c), inputs.period_s
    h = 0.5 * T
    ad, bd = zero_order_hold(inputs.plant, T)
    # [ẋ, x](k+1) = M·[ẋ, x, u + f̄](k): the exact zero-order hold, rows and columns in X's order
    step_matrix = np.array([[ad[1, 1], ad[1, 0], bd[1]], [ad[0, 1], ad[0, 0], bd[0]]])
    p = lyapunov_p_closed_form(c.omega_n, c.xi)
    kp0, kd0 = c.initial_gains()
    B = np.vstack([np.full(n, reg.k_robust_init), kd0, kp0, p[1, 1], p[0, 1]])
    G0 = B[:3].copy()
    G, G_pd, G_robust, GP = B[:3], B[1:3], B[0], B[1:].reshape(2, 2, n)
    gamma_h, gamma_rh = c.gamma * h, c.gamma_robust * h
    x_bufs = [np.empty((3, n)), np.empty((3, n))]
    x_bufs[0][1], x_bufs[0][0] = inputs.x0
    difference = c.derivative == "difference"
    refs, dists = inputs.reference.tolist(), inputs.disturbance.tolist()
    in_place = not difference and not any(refs)      # E is X[:2]: no copy per step
    E_own = np.empty((2, n))
    VS, W4 = np.empty((2, n)), np.empty((2, 2, n))
    v, s = VS
    r_bufs = [np.empty((3, n)), np.empty((3, n))]
    Rs, W3 = np.empty((3, n)), np.empty((3, n))
    z, gs, mask, e_prev, a, u2 = (np.empty(n) for _ in range(6))
    iae, effort, peak_e, peak_u2 = np.zeros(n), np.zeros(n), np.zeros(n), np.zeros(n)
    first_abs_e, first_u2 = np.empty(n), np.empty(n)
    dead, leak, robust = reg.dead_zone, reg.leakage, reg.robust
    tanh_a, tanh_b, tanh_cap = reg.tanh_a, reg.tanh_b, reg.tanh_cap
    ratio, k_max = reg.projection_ratio, reg.k_robust_max
    if ratio > 1.0:
        matched = np.vstack(model_matching_gains(reg.plant, c.omega_n, c.xi)[::-1])   # [K°D, K°P]
        g_lo, g_hi = np.minimum(matched / ratio, matched * ratio), np.maximum(matched / ratio, matched * ratio)
    steps = len(refs)
    rec = {f: np.empty((steps, n)) for f in _REC_FIELDS} if record else None

    def rates(E: np.ndarray, out: np.ndarray, out_pd: np.ndarray, out_robust: np.ndarray) -> None:
        """h·[γ_r·|s|, γ·ė·s, γ·e·s] from E and s into ``out`` (rows ``out_robust``,
        ``out_pd``), zero inside the dead-zone: (16)/(26), (13)/(23) as
        AdaptiveRegulator.gain_rates (its leakage is added by the caller)."""
        np.multiply(gamma_h, s, out=gs)
        np.multiply(gs, E, out=out_pd)
        np.absolute(s, out=out_robust)
        if dead:
            np.greater_equal(out_robust, dead, out=mask)
            out *= mask
        out_robust *= gamma_rh

    # every view the loop uses, made once: (buffer, E = [ẋ, x], x, ẋ, u + f̄, next buffer's [ẋ, x]) …
    xs = [(b, b[:2], b[1], b[0], b[2], other[:2]) for b, other in zip(x_bufs, x_bufs[::-1])]
    rs = [(b, b[1:], b[0], other) for b, other in zip(r_bufs, r_bufs[::-1])]   # … (R, R_pd, R_robust, R_prev)
    W4_left, W4_right, E_rate, E_pos = W4[:, 0], W4[:, 1], E_own[0], E_own[1]

    # X(k − 1) of the first trapezoid: the initial state's (x0 − r(0), ẋ0), as initial_state()
    E_own[1], E_own[0] = inputs.x0[0] - refs[0], inputs.x0[1]
    np.multiply(B[3:], E_own, out=W4[1])
    np.add(W4[1, 0], W4[1, 1], out=s)
    rates(E_own, *rs[1][:3])
    e_prev[:] = E_pos
    t = 0.0
    with np.errstate(all="ignore"):
        for k in range(steps):
            X, E, x, xdot, held, X_next = xs[0]
            R, R_pd, R_robust, R_prev = rs[0]
            if not in_place:
                E = E_own
                np.subtract(x, refs[k], out=E_pos)          # e = x − r
                if not difference:                          # ė = ẋ, or the backward difference of (30)/(32)
                    E_rate[:] = xdot
                elif k:
                    np.subtract(E_pos, e_prev, out=E_rate)
                    E_rate /= T
                    e_prev[:] = E_pos
                else:
                    E_rate[:] = 0.0
            e = x if in_place else E_pos
            np.multiply(GP, E, out=W4)                      # v = K̂D·ė + K̂P·e; s = P22·ė + P12·e
            np.add(W4_left, W4_right, out=VS)
            if robust == "tanh":                            # v −= u_s = −K·tanh((a + b·t)·s)  (28)/(29)
                np.multiply(s, min(tanh_a + tanh_b * t, tanh_cap), out=z)
                np.tanh(z, out=z)
                z *= G_robust
                v += z
            elif robust == "sign":                          # u_s = −K·sgn(s)  (14)/(24)
                np.sign(s, out=z)
                z *= G_robust
                v += z
            if record:
                rec["xdot_rec"][k], rec["x_rec"][k] = xdot, x
                np.negative(v, out=rec["u_rec"][k])
                rec["k_rec"][k], rec["kd_rec"][k], rec["kp_rec"][k] = G
            np.absolute(e, out=a)                           # metrics; the trapezoid's ends after the loop
            iae += a
            np.maximum(peak_e, a, out=peak_e)
            np.multiply(v, v, out=u2)
            effort += u2
            np.maximum(peak_u2, u2, out=peak_u2)
            if k == 0:
                first_abs_e[:], first_u2[:] = a, u2
            rates(E, R, R_pd, R_robust)                     # Step 5: the trapezoid (33)
            np.add(R_prev, R, out=Rs)
            if leak:                                        # −σ·(G − G0) in both rates of the trapezoid
                np.subtract(G, G0, out=W3)
                W3 *= 2.0 * leak * h
                Rs -= W3
            G += Rs
            if ratio > 1.0:
                np.clip(G_pd, g_lo, g_hi, out=G_pd)
            if k_max > 0.0:
                np.clip(G_robust, -k_max, k_max, out=G_robust)
            rs.reverse()
            t += T
            np.subtract(dists[k], v, out=held)              # u + f̄, held over the period
            np.matmul(step_matrix, X, out=X_next)
            xs.reverse()
    out = {
        "iae": T * (iae - 0.5 * (first_abs_e + a)),
        "effort": T * (effort - 0.5 * (first_u2 + u2)),
        "peak_abs_e": peak_e, "peak_abs_u": np.sqrt(peak_u2),
        "kp": G[2].copy(), "kd": G[1].copy(), "k_robust": G[0].copy(),
    }
    out["finite"] = np.isfinite(out["iae"]) & np.isfinite(out["effort"]) & np.all(np.isfinite(G), axis=0)
    if record:
        out.update(rec)
    return out


def closed_loop_radius(plant: PlantChannel, period_s: float, kp: np.ndarray, kd: np.ndarray,
                       derivative: str = "filtered") -> np.ndarray:
    """Per candidate the spectral radius of the digital closed loop of ``plant`` with the
    fixed PD part of (30)/(32), u = −K̂P·x − K̂D·ẋ (ẋ sampled, or the backward difference):
    < 1 is a stable loop (the model-matching design puts its poles at the reference
    model's, exp(λ·T) with λ in the left half plane).  The robust term is left out."""
    ad, bd = zero_order_hold(plant, period_s)
    kp, kd = np.atleast_1d(np.asarray(kp, dtype=float)), np.atleast_1d(np.asarray(kd, dtype=float))
    if derivative == "filtered":                          # state [x, ẋ]
        phi = np.broadcast_to(ad, (kp.size, 2, 2)).copy()
        phi -= bd[None, :, None] * np.stack([kp, kd], axis=1)[:, None, :]
    else:                                                 # state [x(k), ẋ(k), x(k−1)]
        phi = np.zeros((kp.size, 3, 3))
        phi[:, :2, :2] = ad
        phi[:, :2, 0] -= bd[None, :] * (kp + kd / period_s)[:, None]
        phi[:, :2, 2] += bd[None, :] * (kd / period_s)[:, None]
        phi[:, 2, 0] = 1.0
    with np.errstate(all="ignore"):
        finite = np.all(np.isfinite(phi), axis=(1, 2))
        radius = np.full(kp.size, np.inf)
        radius[finite] = np.max(np.abs(np.linalg.eigvals(phi[finite])), axis=1)
    return radius


def measure_throughput(n_candidates: int = 4 * CHUNK, steps: int = 2000, channel: str = "pitch",
                       chunk: int = CHUNK, seed: int = 0) -> dict:
    """Benchmark (wall clock): ``n_candidates`` random pitch (or yaw) candidates around
    the default configuration over ``steps`` cycles of a random disturbance, tanh robust
    term on.  Returns ``candidate_steps_per_s``, ``seconds``, ``n_candidates``, ``steps``,
    ``chunk``, ``channel``."""
    if n_candidates < 1 or steps < 2:
        raise ConfigError(f"throughput needs n_candidates >= 1 and steps >= 2, got {n_candidates}, {steps}")
    config = ControllerConfig()
    cfg = getattr(config, channel)
    rng = np.random.default_rng(seed)

    def spread(value: float) -> np.ndarray:
        return value * rng.uniform(0.5, 2.0, n_candidates)

    cands = Candidates.from_config(channel, config, spread(cfg.omega_n), spread(cfg.xi), spread(cfg.gamma),
                                   spread(cfg.gamma_robust))
    plant = PlantChannel(cfg.a_pos, cfg.a_vel, cfg.b)
    inputs = ChannelInputs(plant, config.period_s, rng.normal(0.0, 2.0, steps), np.zeros(steps), (0.02, 0.0))
    started = time.perf_counter()
    simulate(cands, inputs, chunk=chunk)
    seconds = time.perf_counter() - started
    return {"candidate_steps_per_s": n_candidates * steps / seconds, "seconds": seconds,
            "n_candidates": n_candidates, "steps": steps, "chunk": chunk, "channel": channel}
