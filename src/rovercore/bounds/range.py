"""RangeBounds: what a controller's ``range_bounds`` returns, and the generic ways to get one.

A controller u = clip(pi(x_hat), u_lo, u_hi) with x_hat = x + e, |e| <= ebar, has at each
grid node x the range {clip(pi(x + e)) : |e| <= ebar}. ``RangeBounds`` holds a box
[lo, hi] containing that range, for every node and every error box of a list; a
``ControlSet`` is built from it by ``control_set`` (which adds the times and what the set
was built for). ``interval_range_bounds`` (interval inclusion of the law, sound for any
law the interval arithmetic can trace) and ``corner_range_bounds`` (the corners of the
box, exact for a law monotone in each component) are the two generic estimates.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from ..grid import Grid
from ..interval import interval_bounds

__all__ = ["RangeBounds", "corner_range", "interval_range", "corner_range_bounds", "interval_range_bounds",
           "corner_node_bounds", "interval_node_bounds", "INTERVAL_METHOD", "CORNER_METHOD"]

INTERVAL_METHOD = "interval inclusion of the law over the error box (conservative)"
"""The method label of ``interval_range_bounds``."""
CORNER_METHOD = "corners (monotone law)"
"""The method label of ``corner_range_bounds``."""


@dataclass(frozen=True)
class RangeBounds:
    """Bounds of u = clip(pi(x + e), u_lo, u_hi) over error boxes at every grid node.

    Attributes:
        lo, hi: (n_boxes, *grid.shape, m) bounds (control units); box k is the k-th row of
            the ``ebars`` (n_boxes, n) they were computed for.
        exact: True when each [lo, hi] is exactly the range of the clamped law over its
            error box (component by component); ``control_set`` adds the conditions for an
            exact minimum of the Hamiltonian (a scalar control, a time-invariant bound).
        method: how, for labels (e.g. "corners (monotone law)").
        provenance: which estimate attains each extreme (a pytree or an object with an
            ``estimate`` method), or None.
    """

    lo: jax.Array
    hi: jax.Array
    exact: bool
    method: str
    provenance: Any = None


def corner_range(fn: Callable, x, ebar, u_lo, u_hi):
    """Exact range of a componentwise-monotone law over x + [-ebar, ebar] at every node.

    Args:
        fn: one-estimate law (n,) -> (m,) (or a scalar).
        x: tuple of n node-coordinate arrays (*shape).
        ebar: (n,) half-widths (may be traced).
        u_lo, u_hi: (m,) actuator limits; the law is clamped to them (clamping is
            monotone, so the clamped range is the clamp of the range).

    Returns:
        lo, hi of shape (*shape, m), and the corner index (int8, *shape, m) attaining each.
    """
    n = len(x)
    shape = x[0].shape
    flat = jnp.stack([c.reshape(-1) for c in x], axis=-1)  # (N, n)
    signs = np.array(list(itertools.product((-1.0, 1.0), repeat=n)), dtype=np.float32)  # (2^n, n)
    law = jax.vmap(lambda s: jnp.clip(jnp.atleast_1d(fn(s)), u_lo, u_hi))
    outs = jnp.stack([law(flat + jnp.asarray(sg) * ebar) for sg in signs], axis=0)  # (K, N, m)
    lo, hi = outs.min(0), outs.max(0)
    arg_lo, arg_hi = outs.argmin(0).astype(jnp.int8), outs.argmax(0).astype(jnp.int8)
    m = outs.shape[-1]
    return (lo.reshape(shape + (m,)), hi.reshape(shape + (m,)),
            arg_lo.reshape(shape + (m,)), arg_hi.reshape(shape + (m,)))


def interval_range(fn: Callable, grid: Grid, ebar, u_lo, u_hi):
    """Sound bounds lo, hi (*grid.shape, m) of a one-estimate law (n,) -> (m,) over x +- ebar
    (ebar (n,)) at every node x (interval arithmetic, ``rovercore.interval``), clamped to [u_lo, u_hi]."""
    states = jnp.asarray(grid.states(np.float32)).reshape(-1, grid.ndim)
    e = jnp.asarray(ebar, jnp.float32)
    lo, hi = jax.jit(jax.vmap(lambda x: interval_bounds(lambda s: jnp.atleast_1d(fn(s)), x - e, x + e)))(states)
    m = lo.shape[-1]
    lo = jnp.clip(lo, u_lo, u_hi).reshape(grid.shape + (m,))
    hi = jnp.clip(hi, u_lo, u_hi).reshape(grid.shape + (m,))
    return lo, hi


def interval_range_bounds(fn: Callable, grid: Grid, ebars, u_lo, u_hi) -> RangeBounds:
    """The interval inclusion of ``fn`` (n,) -> (m,) over every box of ``ebars`` (n_boxes, n)
    at every node: sound, conservative (``exact`` False), no provenance."""
    slices = [interval_range(fn, grid, e, u_lo, u_hi) for e in ebars]
    return RangeBounds(jnp.stack([s[0] for s in slices]), jnp.stack([s[1] for s in slices]), exact=False,
                       method=INTERVAL_METHOD)


def corner_range_bounds(fn: Callable, grid: Grid, ebars, u_lo, u_hi) -> RangeBounds:
    """The corners of every box of ``ebars`` (n_boxes, n) at every node: the exact range of a
    law monotone in each component (``exact`` True; nothing here checks the monotonicity).
    Provenance: {"corner_lo", "corner_hi"} (n_boxes, *grid.shape, m) corner indices (into
    ``itertools.product((-1, 1), repeat=n)`` of the signs of e / ebar) and "ebar" (n_boxes, n)."""
    x = grid.coordinates(jnp.float32)
    outs = [corner_range(fn, x, jnp.asarray(e, jnp.float32), u_lo, u_hi) for e in ebars]
    lo = jnp.stack([o[0] for o in outs])
    hi = jnp.stack([o[1] for o in outs])
    prov = {"corner_lo": jnp.stack([o[2] for o in outs]), "corner_hi": jnp.stack([o[3] for o in outs]),
            "ebar": jnp.asarray(ebars, jnp.float32)}
    return RangeBounds(lo, hi, exact=True, method=CORNER_METHOD, provenance=prov)


def corner_node_bounds(fn: Callable, grid: Grid, boxes, u_lo, u_hi) -> RangeBounds:
    """The corners of every node's own error box: ``boxes`` (n_slices, *grid.shape, n) one box
    per node and slice. The exact range of a law monotone in each component over each node's
    box (``exact`` True; nothing here checks the monotonicity). Provenance as
    ``corner_range_bounds``'s, "ebar" the boxes (n_slices, *grid.shape, n)."""
    x = grid.coordinates(jnp.float32)
    n = grid.ndim
    outs = [corner_range(fn, x, jnp.asarray(np.asarray(b).reshape(-1, n), jnp.float32), u_lo, u_hi) for b in boxes]
    prov = {"corner_lo": jnp.stack([o[2] for o in outs]), "corner_hi": jnp.stack([o[3] for o in outs]),
            "ebar": jnp.asarray(np.asarray(boxes), jnp.float32)}
    return RangeBounds(jnp.stack([o[0] for o in outs]), jnp.stack([o[1] for o in outs]), exact=True,
                       method=CORNER_METHOD, provenance=prov)


def interval_node_bounds(fn: Callable, grid: Grid, boxes, u_lo, u_hi) -> RangeBounds:
    """The interval inclusion of ``fn`` (n,) -> (m,) over every node's own error box, ``boxes``
    (n_slices, *grid.shape, n): sound, conservative (``exact`` False), no provenance."""
    states = jnp.asarray(grid.states(np.float32)).reshape(-1, grid.ndim)
    g = lambda s: jnp.atleast_1d(fn(s))
    bound = jax.jit(jax.vmap(lambda x, e: interval_bounds(g, x - e, x + e)))
    los, his = [], []
    for b in boxes:
        lo, hi = bound(states, jnp.asarray(np.asarray(b).reshape(-1, grid.ndim), jnp.float32))
        m = lo.shape[-1]
        los.append(jnp.clip(lo, u_lo, u_hi).reshape(grid.shape + (m,)))
        his.append(jnp.clip(hi, u_lo, u_hi).reshape(grid.shape + (m,)))
    return RangeBounds(jnp.stack(los), jnp.stack(his), exact=False, method=INTERVAL_METHOD)
