"""Control- and disturbance-affine dynamics, the classic differential games.

    x' = f0(x, t) + G(x, t) u + Gd(x, t) d,   u in [u_lo, u_hi],  d in [d_lo, d_hi]

``f0``, ``G`` and ``Gd`` are written in JAX for one state (x of shape (n,), t a
scalar in s) and return (n,), (n, m) and (n, k). With ``params`` given they are
called as ``f0(x, t, params)``: the params are traced, so a new gain neither
recompiles the solver nor stops ``jax.vmap``.

``control="max"`` means the control maximises the value (it tries to stay out of the
target, as in a BRT for safety); ``disturbance="min"`` means the disturbance
minimises it. Both can be flipped.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .hj.hamiltonian import Hamiltonian

__all__ = ["ControlAffineDynamics", "depends_on_time", "box_support", "rk4"]


def rk4(f, x, dt):
    """One classical Runge-Kutta step of x' = f(x) (NumPy or JAX arrays)."""
    k1 = f(x)
    k2 = f(x + 0.5 * dt * k1)
    k3 = f(x + 0.5 * dt * k2)
    k4 = f(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def depends_on_time(fn: Callable, n: int, params=None) -> bool:
    """Whether ``fn(x, t[, params])`` structurally depends on t (a sound over-approximation).

    Walks the jaxpr: an output depends on t if any equation on a path from t to it
    consumes it. Higher-order primitives count as depending on all their inputs.
    """
    x = jnp.zeros((n,), jnp.float32)
    args = () if params is None else (params,)
    closed = jax.make_jaxpr(lambda t: fn(x, t, *args))(jnp.float32(0.0))
    jaxpr = closed.jaxpr
    dep = {id(jaxpr.invars[0])}
    for eqn in jaxpr.eqns:
        if any(id(v) in dep for v in eqn.invars if not hasattr(v, "val")):
            dep.update(id(v) for v in eqn.outvars)
    return any(id(v) in dep for v in jaxpr.outvars if not hasattr(v, "val"))


def box_support(c, lo, hi, mode: str):
    """max (mode "max") or min (mode "min") of c * u over u in [lo, hi], elementwise."""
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
            (x (n,), u (m,), dt, *params) -> x(t + dt); ``step`` (the falsifiers and
            rollouts) uses it instead of RK4 (exact and about 3x cheaper for the Dubins car).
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
        """x' for one state, control and (optional) disturbance."""
        out = self.f0(x, t, *self._args()) + self.G(x, t, *self._args()) @ u
        if self.Gd is not None and d is not None:
            out = out + self.Gd(x, t, *self._args()) @ d
        return out

    def step(self, x, u, dt, d=None):
        """x(t + dt) from x (n,) with u (m,) and d held over the step (time-invariant
        dynamics): the exact flow when there is one and no disturbance acts, else RK4."""
        if self.exact_step is not None and d is None:
            return self.exact_step(x, u, dt, *self._args())
        return rk4(lambda y: self(y, u, 0.0, d), x, dt)

    def with_params(self, params) -> "ControlAffineDynamics":
        return replace(self, params=params)

    def on_grid(self, fn, x, t):
        """Evaluate a one-state function over node coordinates x (tuple of (*shape,))."""
        shape = x[0].shape
        flat = jnp.stack([c.reshape(-1) for c in x], axis=0)  # (n, N)
        out = jax.vmap(lambda s: fn(s, t, *self._args()), in_axes=1, out_axes=-1)(flat)
        return out.reshape(out.shape[:-1] + shape)

    def time_invariant(self, n: int) -> bool:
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
