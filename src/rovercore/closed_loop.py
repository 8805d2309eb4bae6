"""The closed-loop Hamiltonian of a fixed controller under perception error, and verify().

With u = pi(x + e), |e| <= ebar(t), and control-affine dynamics, the adversarial
inputs are e and d, and

    H(x, t, p) = p . f0(x) + min_{u in U(x, t)} p . G(x) u + min_d p . Gd(x) d,

U(x, t) ⊇ {pi(x + e)} the control set. The min over a box U is its support function,
elementwise per control component; for a scalar control with an exact range it is
the exact minimum over errors, otherwise a sound lower bound (so the BRT errs
towards "unsafe").

Times: the solver integrates backward from s = 0 (terminal, V = l) to s = -T; the
forward time since the start is t = T + s. The error bound, the control set and the
dynamics' f0(x, t), G(x, t), Gd(x, t) all see that forward time (``solve()`` on a bare
Hamiltonian passes its own solver times; only this closed-loop Hamiltonian converts).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp

from .bounds.control_set import ControlSet, pair_index
from .bounds.range import corner_range
from .dynamics import ControlAffineDynamics, affine_dissipation, affine_value
from .hj.hamiltonian import Hamiltonian
from .perception import as_error

__all__ = ["closed_loop_hamiltonian", "ClosedLoopParams", "SolverBoxes"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SolverBoxes:
    """A ControlSet as the solver reads it: per control component j, ``lo[j]`` and
    ``hi[j]`` of shape (n_times, *grid.shape), and the forward times (n_times,) (s).

    Why not the ControlSet's (n_times, *grid.shape, m) arrays: with that trailing axis
    XLA's CPU backend fuses the CFL reduction over the slice at t far worse, which
    dominates a time-varying solve.
    """

    lo: tuple
    hi: tuple
    times: Any

    @classmethod
    def of(cls, cs: ControlSet) -> "SolverBoxes":
        m = cs.lo.shape[-1]
        # one control: a reshape drops the trailing axis; several: each component is a copy
        comp = (lambda a, j: jnp.reshape(a, a.shape[:-1])) if m == 1 else (lambda a, j: a[..., j])
        return cls(tuple(comp(cs.lo, j) for j in range(m)), tuple(comp(cs.hi, j) for j in range(m)),
                   jnp.asarray(cs.times))

    def at(self, t):
        """(lo, hi), tuples of m arrays (*grid.shape) at forward time t: the slice of the
        interval [t_k, t_{k+1}] holding t, as ``ControlSet.at``."""
        if self.lo[0].shape[0] == 1:
            return tuple(a[0] for a in self.lo), tuple(a[0] for a in self.hi)
        k = pair_index(self.times, t)
        at = lambda a, i: jax.lax.dynamic_index_in_dim(a, i, axis=0, keepdims=False)
        return tuple(at(a, k) for a in self.lo), tuple(at(a, k) for a in self.hi)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ClosedLoopParams:
    """Traced inputs of the closed-loop Hamiltonian.

    Exactly one of ``control_set`` (precomputed boxes) and ``controller`` (a law declared
    monotone whose corners are evaluated in the solve, so gains and error scales stay
    traced) is used.
    """

    dynamics: ControlAffineDynamics
    horizon: Any
    control_set: SolverBoxes | None = None
    controller: Any = None
    error: Any = None
    time_invariant_error: bool = field(default=True, metadata=dict(static=True))
    time_invariant_dynamics: bool = field(default=True, metadata=dict(static=True))


def _u_limits(dyn):
    return jnp.asarray(dyn.u_lo), jnp.asarray(dyn.u_hi)


def _control_box(t, x, P: ClosedLoopParams):
    """(lo, hi) as tuples of m arrays (*shape) at solver time t."""
    if P.control_set is not None:
        return P.control_set.at(P.horizon + t)
    u_lo, u_hi = _u_limits(P.dynamics)
    ebar = jnp.asarray(P.error(P.horizon + t), x[0].dtype)
    lo, hi, _, _ = corner_range(P.controller.one, x, ebar, u_lo, u_hi)
    m = lo.shape[-1]
    return tuple(lo[..., j] for j in range(m)), tuple(hi[..., j] for j in range(m))


def _precompute(x, P: ClosedLoopParams):
    pre = {}
    if P.time_invariant_dynamics:
        pre["fields"] = P.dynamics.fields(x, 0.0)
    if P.control_set is None and P.time_invariant_error or (
            P.control_set is not None and P.control_set.times.shape[0] == 1):
        pre["U"] = _control_box(jnp.zeros((), x[0].dtype), x, P)
    return pre


def _coefficients(t, x, P: ClosedLoopParams, pre):
    # t is the solver time; the dynamics see the forward time, as the error bound does
    fields = pre["fields"] if "fields" in pre else P.dynamics.fields(x, P.horizon + t)
    U = pre["U"] if "U" in pre else _control_box(t, x, P)
    return {"fields": fields, "U": U}


def _value(c, p, P: ClosedLoopParams):
    lo, hi = c["U"]
    return affine_value(c["fields"], p, lo, hi, "min", P.dynamics)  # the error adversary minimises


def _dissipation(c, P: ClosedLoopParams):
    lo, hi = c["U"]
    return affine_dissipation(c["fields"], lo, hi, P.dynamics)


def _check_pytree(controller) -> None:
    """Refuse a controller the solve cannot take as a traced argument (not a JAX pytree)."""
    leaves = jax.tree_util.tree_leaves(controller)
    if any(leaf is controller for leaf in leaves):
        raise TypeError(f"{type(controller).__name__} is declared monotone, so its corners are evaluated inside the "
                        "compiled solve, which needs it as a JAX pytree: register the class (e.g. "
                        "@jax.tree_util.register_dataclass on a frozen dataclass), or declare monotone=False")


def closed_loop_hamiltonian(dynamics: ControlAffineDynamics, horizon, *, control_set: ControlSet | None = None,
                            controller=None, error=None, n: int) -> Hamiltonian:
    """The closed-loop Hamiltonian for a solve over [-horizon, 0] (solver time).

    Give either a precomputed ``control_set`` or a ``controller`` declared monotone (a JAX
    pytree) with its ``error`` bound (corners evaluated inside the solve, all traced).
    """
    if (control_set is None) == (controller is None):
        raise ValueError("give exactly one of control_set and controller")
    if controller is not None:
        if not controller.monotone:
            raise ValueError("only controllers declared monotone have their control set evaluated in the solve; "
                             "compute a ControlSet first for other controllers")
        _check_pytree(controller)
        error = as_error(error)
        ti_err = bool(error.time_invariant)
    else:
        ti_err = control_set.lo.shape[0] == 1
        # the solver needs the boxes only; provenance stays with the caller's ControlSet
        control_set = SolverBoxes.of(control_set)
    ti_dyn = dynamics.time_invariant(n)
    P = ClosedLoopParams(dynamics, jnp.asarray(horizon, jnp.float32), control_set, controller, error, ti_err,
                         ti_dyn)
    time_invariant = ti_dyn and ti_err
    return Hamiltonian(_coefficients, _value, _dissipation, params=P, time_invariant=time_invariant,
                       name="closed loop (perception error)", precompute=_precompute)
