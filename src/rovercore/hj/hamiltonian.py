"""The Hamiltonian interface the solver consumes, and the Lax-Friedrichs flux.

The solver knows nothing about controllers or dynamics. It asks a Hamiltonian for

* ``precompute(x, params)`` (optional): arrays that depend on the state only (drift
  on the grid, ...), computed once per solve;
* ``coefficients(t, x, params, pre)``: whatever state- and time-dependent arrays the
  Hamiltonian needs (``pre`` is the precomputed pytree or None), computed once when
  the Hamiltonian is time invariant and at every Runge-Kutta stage otherwise;
* ``value(coeffs, p, params)``: H at every node for co-states ``p`` (a tuple of
  ``ndim`` arrays of the grid's shape);
* ``dissipation(coeffs, params)``: per-axis bounds alpha_i >= max |dH/dp_i| at every
  node (a tuple of ``ndim`` arrays broadcastable to the grid's shape).

``x`` is the tuple of node coordinates (component first, each of the grid's shape).
Everything is elementwise over the grid: no per-node vmap, so XLA fuses it.

A Hamiltonian is a JAX pytree whose array fields (``params``) are traced, so a
new parameter value (a gain, an error bound) reuses the compiled solver and
``jax.vmap`` batches over it.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Callable

import jax
import jax.numpy as jnp

__all__ = ["Hamiltonian", "lax_friedrichs"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class Hamiltonian:
    """A Hamiltonian given by plain functions plus traced parameters.

    Args:
        coefficients: (t, x, params, pre) -> pytree of arrays; t a scalar time (s), x a
            tuple of ndim node-coordinate arrays, pre the output of precompute or None.
        value: (coeffs, p, params) -> H, an array of the grid's shape.
        dissipation: (coeffs, params) -> tuple of ndim arrays alpha_i >= |dH/dp_i|.
        params: pytree of arrays (traced).
        time_invariant: True when neither H nor alpha depends on t (alpha and the time
            step are then computed once per solve).
        name: a label for reports.
        precompute: optional (x, params) -> pytree, evaluated once per solve.
    """

    coefficients: Callable = field(metadata=dict(static=True))
    value: Callable = field(metadata=dict(static=True))
    dissipation: Callable = field(metadata=dict(static=True))
    params: Any = None
    time_invariant: bool = field(default=False, metadata=dict(static=True))
    name: str = field(default="hamiltonian", metadata=dict(static=True))
    precompute: Callable | None = field(default=None, metadata=dict(static=True))


def lax_friedrichs(H, left, right, alpha, direction):
    """Lax-Friedrichs numerical Hamiltonian of the *signed* Hamiltonian ``direction * H``.

    Args:
        H: callable p -> H(p) at every node (p a tuple of arrays).
        left, right: tuples of one-sided derivatives per axis.
        alpha: tuple of per-axis dissipation coefficients.
        direction: +1 for a forward solve, -1 for a backward one.

    Returns:
        direction * H((left + right) / 2) - sum_i alpha_i (right_i - left_i) / 2
    """
    p = tuple(0.5 * (l + r) for l, r in zip(left, right))
    out = direction * H(p)
    for a, l, r in zip(alpha, left, right):
        out = out - 0.5 * a * (r - l)
    return out


def global_alpha(alpha):
    """Global Lax-Friedrichs: the grid-wide maximum of each alpha_i (more dissipative)."""
    return tuple(jnp.max(jnp.abs(a)) for a in alpha)
