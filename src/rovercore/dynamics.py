"""Control- and disturbance-affine dynamics, the classic differential games.

    x' = f0(x, t) + G(x, t) u + Gd(x, t) d,   u in [u_lo, u_hi],  d in [d_lo, d_hi]

``f0``, ``G`` and ``Gd`` are written in JAX for one state (x of shape (n,), t a
scalar in s) and return (n,), (n, m) and (n, k). With ``params`` given they are
called as ``f0(x, t, params)``: the params are traced, so a new gain neither
recompiles the solver nor stops ``jax.vmap``.

``control="max"`` means the control maximises the value (it tries to stay out of the
target, as in a BRT for safety); ``disturbance="min"`` means the disturbance
minimises it. Both can be flipped.

The closed loop every rollout and falsifier simulates (docs/concepts/closed_loop.md) is
built here: ``piece_schedule`` (the pieces of the horizon), ``admissible_bounds`` (the
error bound admissible over every instant of each piece) and ``loop_step`` (one RK4 step
per piece with the control re-evaluated at every stage, the dynamics at forward time).

Two variants of that loop share it (docs/guide/falsify.md, "State-dependent bounds and the
zero-order hold"):

* a state-dependent bound ebar(x, t) (``rovercore.state_error``, x the true state): the
  error held over a piece is w_k * b_k, w_k in [-1, 1]^n, b_k chosen along the trajectory
  by ``held_error`` (ebar at the piece's start, its predicted end and midpoint, shrunk by
  ``STATE_BOUND_SHRINK``) so that it rarely leaves ebar(x(s), s) during the piece; the
  replay checks that it does not;
* the sampled-data loop (``controller_period`` Δ s, ``check_controller_period``): the
  controller samples x_hat = x(t_k) + e_k at t_k = k Δ and holds u over [t_k, t_k + Δ)
  (``zoh_step``: RK4 substeps under the held u); the error belongs to the sampling
  instant, |e_k| <= ebar(x(t_k), t_k) (``sample_bounds`` for bounds of t only).
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .hj.hamiltonian import Hamiltonian
from .interval import depends_on_time
from .perception import as_error, error_bound, error_inf

__all__ = ["ControlAffineDynamics", "depends_on_time", "box_support", "rk4", "PieceSchedule", "piece_schedule",
           "admissible_bounds", "loop_step", "disturbance_count", "zero_disturbance", "check_controller_period",
           "loop_pieces", "sample_bounds", "zoh_step", "held_error", "STATE_BOUND_SHRINK"]

STATE_BOUND_SHRINK = 0.95
"""The factor on a state-dependent bound's value that ``held_error`` holds an error within:
the margin that keeps |e_k| <= ebar(x(s), s) at the replay's float64 states between the
instants the falsifier's float32 loop looked at (dimensionless, in (0, 1])."""


def rk4(f, x, dt):
    """One classical Runge-Kutta step of x' = f(x) over dt (s): x of any shape, f(x) of the
    same shape (NumPy or JAX arrays); returns x(t + dt), same shape."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


@dataclass(frozen=True)
class PieceSchedule:
    """The pieces of a horizon [0, T] (s) over which e and d are held.

    ``starts`` (K,) and ``lengths`` (K,) in s, float64: t_k = k dt, and every piece is dt
    long except the last, which ends at T exactly (it may be shorter than dt).
    """

    horizon: float
    dt: float
    starts: np.ndarray
    lengths: np.ndarray

    @property
    def K(self) -> int:
        """The number of pieces."""
        return len(self.starts)

    @property
    def ends(self) -> np.ndarray:
        """t_{k+1} (K,), the last exactly the horizon."""
        return np.append(self.starts[1:], self.horizon)

    @property
    def times(self) -> np.ndarray:
        """t_0 .. t_K (K + 1,): the instants where l is checked."""
        return np.append(self.starts, self.horizon)


def piece_schedule(horizon: float, dt: float) -> PieceSchedule:
    """K = ceil(T / dt) pieces of [0, T] (``horizon`` T and ``dt`` in s; a relative slack of
    1e-9, so T = 5, dt = 0.01 is 500 pieces, not 501), starting at k dt; the last ends at T."""
    T, dt = float(horizon), float(dt)
    if not (np.isfinite(T) and np.isfinite(dt)) or T <= 0 or dt <= 0:
        raise ValueError(f"the horizon and dt must be finite and > 0, got {horizon} and {dt}")
    K = max(1, int(np.ceil(T / dt * (1.0 - 1e-9))))
    starts = np.arange(K) * dt
    lengths = np.append(np.diff(starts), T - starts[-1])
    return PieceSchedule(T, dt, starts, lengths)


def admissible_bounds(error, schedule: PieceSchedule, n: int) -> np.ndarray:
    """The half-widths (K, n), float32, in state units, an error held over piece k may use:
    ``perception.error_inf`` over [t_k, t_{k+1}] rounded down to float32, so |e_k| <= this
    box is admissible at every instant of the piece (float32 signals included). ``error``:
    any bound ``perception.as_error`` accepts; ``n``: the state dimension."""
    err = as_error(error)
    if err.time_invariant:
        b = np.broadcast_to(error_bound(err, 0.0, n), (schedule.K, n))
    else:
        b = np.stack([error_inf(err, t0, t1, n) for t0, t1 in zip(schedule.starts, schedule.ends)])
    b32 = b.astype(np.float32)
    # round toward 0 where float32 rounding went up: the signal must stay inside the float64 bound
    return np.where(b32.astype(np.float64) > b, np.nextafter(b32, np.float32(0)), b32)


def check_controller_period(controller_period) -> float | None:
    """``controller_period`` (s) as a float, None for the continuous loop; a ValueError
    unless it is None or a real number (a Python or NumPy scalar, or a 0-d array; not a bool
    or a string), finite and > 0."""
    if controller_period is None:
        return None
    p = controller_period
    dt = getattr(p, "dtype", None)
    number = (isinstance(p, (int, float, np.integer, np.floating)) if dt is None else
              (np.ndim(p) == 0 and (np.issubdtype(dt, np.integer) or np.issubdtype(dt, np.floating))))
    if isinstance(p, (bool, np.bool_)) or not number:
        raise ValueError(f"controller_period must be None (the continuous loop) or a period in s as a number "
                         f"(e.g. 0.05 for a 20 Hz camera), got {controller_period!r} of type "
                         f"{type(controller_period).__name__}")
    p = float(p)
    if not np.isfinite(p) or p <= 0:
        raise ValueError(f"controller_period must be finite and > 0 s (the controller's sampling period), got "
                         f"{controller_period!r}; pass None for the continuous loop")
    return p


def loop_pieces(horizon: float, dt: float, controller_period=None) -> tuple[PieceSchedule, int | None]:
    """(schedule, substeps) of the loop over [0, horizon] (s).

    Continuous (``controller_period`` None): the pieces of ``piece_schedule(horizon, dt)``,
    one ``loop_step`` each; substeps None. Sampled-data (period Δ s): pieces of length Δ
    (``piece_schedule(horizon, Δ)``: the last piece ends at the horizon and is shorter when
    Δ does not divide it), each integrated with ``substeps`` = ceil(Δ / dt) RK4 substeps
    (of length h / substeps) under the held control: ``dt`` is then the integration step."""
    p = check_controller_period(controller_period)
    if p is None:
        return piece_schedule(horizon, dt), None
    if not (np.isfinite(float(dt)) and float(dt) > 0):
        raise ValueError(f"dt must be finite and > 0, got {dt}")
    return piece_schedule(horizon, p), max(1, int(np.ceil(p / float(dt) * (1.0 - 1e-9))))


def sample_bounds(error, schedule: PieceSchedule, n: int) -> np.ndarray:
    """The half-widths (K, n), float32, an error sampled at t_k (the zero-order hold's
    sampling instants, the pieces' starts) may use: ``perception.error_bound`` at t_k,
    rounded down to float32. For a state-dependent bound this is its global sup (an upper
    bound for sizing; ``held_error`` gives the state's own)."""
    err = as_error(error)
    if err.time_invariant:
        b = np.broadcast_to(error_bound(err, 0.0, n), (schedule.K, n))
    else:
        b = np.stack([error_bound(err, t, n) for t in schedule.starts])
    b32 = b.astype(np.float32)
    return np.where(b32.astype(np.float64) > b, np.nextafter(b32, np.float32(0)), b32)


def zoh_step(dynamics: "ControlAffineDynamics", control: Callable, x, t, h, e, d=None, substeps: int = 1,
             failure: Callable | None = None):
    """x(t + h) from x (n,) under the zero-order hold: u = control(x + e) (m,) sampled once at
    t and held, ``substeps`` classical RK4 steps of x' = f0(x, s) + G(x, s) u + Gd(x, s) d
    (stages at their forward times s, in s). With ``failure``: (x(t + h), min of l over the
    substeps' ends), so a collision between two samples counts. Traceable."""
    args = dynamics._args()
    u = control(x + e)
    hs = h / substeps

    def f(y, s):
        out = dynamics.f0(y, s, *args) + dynamics.G(y, s, *args) @ u
        if d is not None and dynamics.Gd is not None:
            out = out + dynamics.Gd(y, s, *args) @ d
        return out

    def sub(carry, j):
        y, m = carry
        s = t + j * hs
        k1 = f(y, s)
        k2 = f(y + 0.5 * hs * k1, s + 0.5 * hs)
        k3 = f(y + 0.5 * hs * k2, s + 0.5 * hs)
        k4 = f(y + hs * k3, s + hs)
        y = y + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        return (y, m if failure is None else jnp.fmin(m, failure(y))), None

    m0 = jnp.asarray(jnp.inf, x.dtype)
    (y, m), _ = jax.lax.scan(sub, (x, m0), jnp.arange(substeps))
    return y if failure is None else (y, m)


def held_error(dynamics: "ControlAffineDynamics", control: Callable, error, w, x, t, h, d=None, *,
               zoh: bool = False, shrink: float = STATE_BOUND_SHRINK):
    """The error e_k = w * b (n,) held over the piece [t, t + h] (s) from the state x (n,),
    for a state-dependent bound ``error`` (its traceable ``at(x, t)``) and a direction
    w (n,) in [-1, 1]^n. Traceable.

    ``zoh`` (the sampled loop): the error is the sample's, b = shrink * ebar(x, t).
    Continuous: the error is held while the state moves, so b = shrink * min of ebar at
    (x, t), (x, t + h), the predicted end state (one ``loop_step`` with w * shrink times the
    first two) at t + h and the midpoint of x and that end at t + h/2. This makes the held
    error admissible at the replay's dense states in all but sharp bounds; the replay
    (``rovercore.replay``) checks every substep and confirms nothing else."""
    at = error.at
    if zoh:
        return w * (shrink * at(x, t))
    b0 = jnp.minimum(at(x, t), at(x, t + h))
    xp = loop_step(dynamics, control, x, t, h, w * (shrink * b0), d)
    b = jnp.minimum(b0, jnp.minimum(at(xp, t + h), at(0.5 * (x + xp), t + 0.5 * h)))
    return w * (shrink * b)


def loop_step(dynamics: "ControlAffineDynamics", control: Callable, x, t, h, e, d=None):
    """x(t + h) from x (n,) over one piece: classical RK4 of
    x' = f0(x, s) + G(x, s) control(x + e) + Gd(x, s) d with e (n,) and d (k,) held and the
    control re-evaluated at every stage (not held: that would be a zero-order hold), the
    dynamics at the stages' forward times s = t, t + h/2, t + h/2, t + h (s). ``control``:
    x_hat (n,) -> u (m,), already clipped to the control box. Traceable."""
    args = dynamics._args()

    def f(y, s):
        out = dynamics.f0(y, s, *args) + dynamics.G(y, s, *args) @ control(y + e)
        if d is not None and dynamics.Gd is not None:
            out = out + dynamics.Gd(y, s, *args) @ d
        return out

    k1 = f(x, t)
    k2 = f(x + 0.5 * h * k1, t + 0.5 * h)
    k3 = f(x + 0.5 * h * k2, t + 0.5 * h)
    k4 = f(x + h * k3, t + h)
    return x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def disturbance_count(dynamics: "ControlAffineDynamics") -> int:
    """k, the number of disturbance inputs (the length of ``d_lo``); 0 without ``Gd``."""
    return 0 if dynamics.Gd is None else int(np.asarray(dynamics.d_lo).shape[0])


def zero_disturbance(dynamics: "ControlAffineDynamics"):
    """The disturbance of a loop that is given none: d = 0 clipped into [d_lo, d_hi], (k,)
    float32 (a JAX array, traceable), or None without ``Gd``."""
    if dynamics.Gd is None:
        return None
    return jnp.clip(jnp.zeros_like(jnp.asarray(dynamics.d_lo, jnp.float32)), dynamics.d_lo, dynamics.d_hi)


def box_support(c, lo, hi, mode: str):
    """max (mode "max") or min (mode "min") of c * u over u in [lo, hi], elementwise: c, lo and
    hi broadcast together (scalars or node arrays); the result has their broadcast shape."""
    a, b = c * lo, c * hi
    return jnp.maximum(a, b) if mode == "max" else jnp.minimum(a, b)


def _as_vector(v, name) -> jax.Array:
    a = jnp.atleast_1d(jnp.asarray(v, jnp.float32 if not jax.config.jax_enable_x64 else None))
    if a.ndim != 1:
        raise ValueError(f"{name} must be a vector, got shape {a.shape}")
    if not bool(jnp.all(jnp.isfinite(a))):
        raise ValueError(f"{name} must be finite, got {np.asarray(a).tolist()}")
    return a


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ControlAffineDynamics:
    """x' = f0(x, t) + G(x, t) u + Gd(x, t) d with box inputs.

    Args:
        f0: drift, (x (n,), t) -> (n,).
        G: control matrix, (x, t) -> (n, m).
        u_lo, u_hi: control bounds, (m,).
        Gd, d_lo, d_hi: disturbance matrix (x, t) -> (n, k) and bounds (k,); optional.
        control: "max" or "min" (what the control does to the value).
        disturbance: "min" or "max".
        params: optional pytree of arrays passed as a third argument to f0, G, Gd.
        exact_step: optional closed-form flow under a control held over a step,
            (x (n,), u (m,), dt, *params) -> x(t + dt), used by ``step`` (a held control:
            not the closed loop of the falsifiers and rollouts, see ``loop_step``).
    """

    f0: Callable = field(metadata=dict(static=True))
    G: Callable = field(metadata=dict(static=True))
    u_lo: Any = None
    u_hi: Any = None
    Gd: Callable | None = field(default=None, metadata=dict(static=True))
    d_lo: Any = None
    d_hi: Any = None
    control: str = field(default="max", metadata=dict(static=True))
    disturbance: str = field(default="min", metadata=dict(static=True))
    params: Any = None
    exact_step: Callable | None = field(default=None, metadata=dict(static=True))

    def __post_init__(self):
        if self.control not in ("max", "min") or self.disturbance not in ("max", "min"):
            raise ValueError(f"control and disturbance must be 'max' or 'min', got "
                             f"{self.control!r}, {self.disturbance!r}")
        # Validation runs only on concrete inputs (pytree unflattening inside jit
        # passes tracers, which were validated when the object was first made).
        if _concrete(self.u_lo) and _concrete(self.u_hi):
            lo, hi = _as_vector(self.u_lo, "u_lo"), _as_vector(self.u_hi, "u_hi")
            if lo.shape != hi.shape:
                raise ValueError(f"u_lo and u_hi must have the same shape, got {lo.shape} and {hi.shape}")
            if bool(jnp.any(lo > hi)):
                raise ValueError(f"u_lo > u_hi: {np.asarray(lo).tolist()} > {np.asarray(hi).tolist()}; swap them")
            object.__setattr__(self, "u_lo", lo)
            object.__setattr__(self, "u_hi", hi)
        if self.Gd is not None and _concrete(self.d_lo) and _concrete(self.d_hi):
            lo, hi = _as_vector(self.d_lo, "d_lo"), _as_vector(self.d_hi, "d_hi")
            if lo.shape != hi.shape or bool(jnp.any(lo > hi)):
                raise ValueError(f"disturbance bounds must have equal shapes and d_lo <= d_hi, got "
                                 f"{np.asarray(lo).tolist()}, {np.asarray(hi).tolist()}")
            object.__setattr__(self, "d_lo", lo)
            object.__setattr__(self, "d_hi", hi)

    # ---------------------------------------------------------------- evaluation
    def _args(self):
        return () if self.params is None else (self.params,)

    def __call__(self, x, u, t=0.0, d=None):
        """x' (n,) for one state x (n,), control u (m,), forward time t (s) and optional
        disturbance d (k,) (ignored without ``Gd``)."""
        out = self.f0(x, t, *self._args()) + self.G(x, t, *self._args()) @ u
        if self.Gd is not None and d is not None:
            out = out + self.Gd(x, t, *self._args()) @ d
        return out

    def step(self, x, u, dt, d=None):
        """x(t + dt) from x (n,) with u (m,) and d held over the step, read at t = 0
        (time-invariant dynamics): the exact flow when there is one and no disturbance acts,
        else RK4. A held control is not the closed loop verify() analyses (the falsifiers and
        rollouts use ``loop_step``)."""
        if self.exact_step is not None and d is None:
            return self.exact_step(x, u, dt, *self._args())
        return rk4(lambda y: self(y, u, 0.0, d), x, dt)

    def with_params(self, params) -> "ControlAffineDynamics":
        """A copy with ``params`` (the pytree passed to f0, G and Gd) replaced."""
        return replace(self, params=params)

    def on_grid(self, fn, x, t):
        """Evaluate a one-state function over node coordinates x (tuple of (*shape,))."""
        shape = x[0].shape
        flat = jnp.stack([c.reshape(-1) for c in x], axis=0)  # (n, N)
        out = jax.vmap(lambda s: fn(s, t, *self._args()), in_axes=1, out_axes=-1)(flat)
        return out.reshape(out.shape[:-1] + shape)

    def time_invariant(self, n: int) -> bool:
        """Whether none of f0, G, Gd can depend on t (``depends_on_time``), for state dimension n."""
        fns = [self.f0, self.G] + ([self.Gd] if self.Gd is not None else [])
        return not any(depends_on_time(f, n, self.params) for f in fns)

    def hamiltonian(self, n: int) -> Hamiltonian:
        """The game's Hamiltonian, for a state dimension n."""
        if self.u_lo is None or self.u_hi is None:
            raise ValueError("ControlAffineDynamics needs u_lo and u_hi (the control bounds)")
        if self.Gd is not None and (self.d_lo is None or self.d_hi is None):
            raise ValueError("ControlAffineDynamics: Gd given without d_lo and d_hi")
        # Module-level functions (stable identities) so that the compiled solver is
        # reused for every new instance with the same functions and shapes.
        return Hamiltonian(_coefficients, _value, _dissipation, params=self,
                           time_invariant=self.time_invariant(n), name="control-affine game")

    def fields(self, x, t) -> dict:
        """f0 (n, *shape), G (n, m, *shape) and Gd (n, k, *shape) over node coordinates x."""
        c = {"f0": self.on_grid(self.f0, x, t), "G": self.on_grid(self.G, x, t)}
        if self.Gd is not None:
            c["Gd"] = self.on_grid(self.Gd, x, t)
        return c


def _coefficients(t, x, dyn: ControlAffineDynamics, pre=None):
    return dyn.fields(x, t)


def affine_value(fields, p, u_lo, u_hi, u_mode: str, dyn: ControlAffineDynamics):
    """p . f0 + opt_{u in [u_lo, u_hi]} p . G u + opt_d p . Gd d at every node.

    ``u_lo[j]``, ``u_hi[j]`` are scalars or node arrays; ``u_mode`` is "max" or "min".
    """
    h = sum(pi * fi for pi, fi in zip(p, fields["f0"]))
    for j in range(fields["G"].shape[1]):
        h = h + box_support(sum(pi * gi for pi, gi in zip(p, fields["G"][:, j])), u_lo[j], u_hi[j], u_mode)
    if dyn.Gd is not None:
        for k in range(fields["Gd"].shape[1]):
            h = h + box_support(sum(pi * gi for pi, gi in zip(p, fields["Gd"][:, k])),
                                dyn.d_lo[k], dyn.d_hi[k], dyn.disturbance)
    return h


def affine_dissipation(fields, u_lo, u_hi, dyn: ControlAffineDynamics):
    """alpha_i = |f0_i| + sum_j |G_ij| max(|u_lo_j|, |u_hi_j|) + sum_k |Gd_ik| max|d_k| >= |dH/dp_i|."""
    alpha = []
    for i in range(fields["f0"].shape[0]):
        a = jnp.abs(fields["f0"][i])
        for j in range(fields["G"].shape[1]):
            a = a + jnp.abs(fields["G"][i, j]) * jnp.maximum(jnp.abs(u_lo[j]), jnp.abs(u_hi[j]))
        if dyn.Gd is not None:
            dmax = jnp.maximum(jnp.abs(dyn.d_lo), jnp.abs(dyn.d_hi))
            for k in range(fields["Gd"].shape[1]):
                a = a + jnp.abs(fields["Gd"][i, k]) * dmax[k]
        alpha.append(a)
    return tuple(alpha)


def _value(c, p, dyn: ControlAffineDynamics):
    return affine_value(c, p, dyn.u_lo, dyn.u_hi, dyn.control, dyn)


def _dissipation(c, dyn: ControlAffineDynamics):
    return affine_dissipation(c, dyn.u_lo, dyn.u_hi, dyn)


def _concrete(v) -> bool:
    """A concrete numeric leaf (not a tracer or a pytree-machinery placeholder)."""
    if isinstance(v, jax.core.Tracer):
        return False
    return isinstance(v, (np.ndarray, jax.Array, list, tuple, float, int, np.number))
