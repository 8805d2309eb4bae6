"""Set-based BRT over-approximation with immrax, the peer of the HJ result.

A set-based tool answers the same question as ``verify`` by forward reachability of
the time-reversed closed loop

    y' = -f(y, clip(pi(y + e))),   |e| <= ebar,   y(0) in the failure set,

whose reachable tube over [0, T] contains every state that some admissible error
signal drives into the failure set within T (the BRT). The propagation is immrax's
(PyPI ``immrax``): its mixed-monotone embedding system (``immrax.embed``) of an
inclusion function built from ``immrax.natif`` (natural inclusion of the plant) and
``immrax.crown`` (linear bounds of the network over the perceived box y + [-ebar, ebar],
clamped to the actuator limits). The initial set is partitioned into boxes (the
obstacle's bounding square split n_xy x n_xy, keeping the boxes that meet the disc, times
n_theta slices of the heading, as the paper does for NNV's 100 theta slices); each box
is propagated on its own (vmap) with explicit Euler steps of the embedding system, the
discretisation immrax's examples use. The boxes are rasterised outward onto the HJ grid:
a node is in the set when its cell meets the hull of two consecutive boxes.

Only the glue is ours: the inclusion function, the partition and the rasterisation
(a difference array, so that 10^5-10^6 boxes cost one pass over the grid). immrax is an
optional dependency (``pip install rovercore[compare]``); importing this module does
not need it, calling ``reach_boxes`` does.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np
from jax._src.lax import lax as jax_lax  # the ``stack`` primitive immrax 0.3.8 does not know

from ..._util import pad_indices, progress_bar
from ...controllers import MLPController
from ...dynamics import ControlAffineDynamics
from ...grid import Grid

__all__ = ["relu_layers", "obstacle_partition", "reach_boxes", "rasterise", "require_immrax"]


def require_immrax():
    """The ``immrax`` module, with JAX's ``stack`` primitive registered for its natural
    inclusion; ImportError naming the install command when immrax is missing."""
    try:
        import immrax  # deferred: immrax is an optional dependency (rovercore[compare])
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise ImportError("the set-based peer needs immrax: pip install 'rovercore[compare]' "
                          "(or pip install 'immrax>=0.3.8,<0.4')") from exc
    _register_stack(immrax)
    return immrax


def _register_stack(immrax):
    """jnp.stack lowers to a ``stack`` primitive in recent JAX, which immrax 0.3.8's
    natural inclusion does not know; stacking acts on lower and upper bounds alike."""
    from immrax.inclusion import nif  # deferred: immrax is an optional dependency (rovercore[compare])

    stack_p = getattr(jax_lax, "stack_p", None)
    if stack_p is None or stack_p in nif.inclusion_registry:
        return
    Interval = immrax.Interval

    def _stack(*args, **params):
        lower = [a.lower if isinstance(a, Interval) else a for a in args]
        upper = [a.upper if isinstance(a, Interval) else a for a in args]
        return Interval(stack_p.bind(*lower, **params), stack_p.bind(*upper, **params))

    nif.inclusion_registry[stack_p] = _stack


def relu_layers(net: MLPController) -> list[tuple[np.ndarray, np.ndarray]]:
    """The affine layers of an ``MLPController`` on the raw state, normalisation and output
    scaling folded in (W (out, in), b (out,)); for pure ReLU nets without embedding.

    immrax's linear bound propagation knows affine maps and max, not division; folding
    gives the same function exactly (up to float rounding) and lets CROWN see it whole.
    """
    if net.periodic_inputs:
        raise ValueError("the set-based peer takes a network on the raw state; this one embeds inputs "
                         f"{net.periodic_inputs} as (sin, cos). Train it without periodic_inputs")
    if np.any(np.isfinite(np.asarray(net.in_min))) or np.any(np.isfinite(np.asarray(net.in_max))):
        raise ValueError("the set-based peer does not fold input clipping (in_min/in_max); use a net without it")
    acts = tuple(net.activations)
    if any(a != "relu" for a in acts[:-1]) or acts[-1] != "identity":
        raise ValueError(f"the set-based peer takes ReLU hidden layers and a linear output, got {acts}")
    ws = [(np.asarray(W, np.float64), np.asarray(b, np.float64)) for W, b in net.weights]
    std, mean = np.asarray(net.in_std, np.float64), np.asarray(net.in_mean, np.float64)
    W0, b0 = ws[0]
    ws[0] = (W0 / std, b0 - (W0 / std) @ mean)
    sc, off = np.asarray(net.out_scale, np.float64), np.asarray(net.out_offset, np.float64)
    W, b = ws[-1]
    ws[-1] = (W * sc[:, None], b * sc + off)
    return [(W.astype(np.float32), b.astype(np.float32)) for W, b in ws]


def obstacle_partition(center, radius: float, n_xy: int, n_theta: int, theta_lo: float = -np.pi,
                       theta_hi: float = np.pi):
    """Boxes covering the cylinder {|p - center| <= radius} x [theta_lo, theta_hi].

    center (2,) and radius in m, heading range in rad. Returns lo, hi (P, 3) (m, m, rad):
    the bounding square split into n_xy x n_xy boxes, those that
    meet the disc, times n_theta equal heading slices.
    """
    if n_xy < 1 or n_theta < 1 or radius <= 0:
        raise ValueError(f"need n_xy >= 1, n_theta >= 1 and radius > 0, got {n_xy}, {n_theta}, {radius}")
    cx, cy = float(center[0]), float(center[1])
    e = np.linspace(-radius, radius, n_xy + 1)
    th = np.linspace(theta_lo, theta_hi, n_theta + 1)
    lo, hi = [], []
    for i in range(n_xy):
        for j in range(n_xy):
            # closest point of the box to the centre: the box meets the disc iff it is within r
            qx = np.clip(0.0, e[i], e[i + 1])
            qy = np.clip(0.0, e[j], e[j + 1])
            if qx * qx + qy * qy > radius * radius:
                continue
            for k in range(n_theta):
                lo.append((cx + e[i], cy + e[j], th[k]))
                hi.append((cx + e[i + 1], cy + e[j + 1], th[k + 1]))
    return np.asarray(lo, np.float64), np.asarray(hi, np.float64)


def reach_boxes(dynamics: ControlAffineDynamics, net: MLPController, ebar, lo, hi, horizon: float, dt: float, *,
                batch: int = 512, progress: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Boxes over-approximating the time-reversed closed loop from each initial box.

    Args:
        dynamics: ControlAffineDynamics (time-invariant, no disturbance).
        net: MLPController (pure ReLU, raw state).
        ebar: (n,) error half-widths, state units.
        lo, hi: (P, n) initial boxes, state units.
        horizon, dt: s; K = round(horizon / dt) Euler steps.
        batch: boxes per compiled call (the last chunk is padded to it).
        progress: show a progress bar over the chunks.

    Returns:
        lo, hi of shape (P, K + 1, n): the box at reversed time k dt (k = 0 is the start).
    """
    irx = require_immrax()
    if dynamics.Gd is not None:
        raise ValueError("the set-based peer handles closed loops without disturbance")
    K = int(round(horizon / dt))
    if K < 1:
        raise ValueError(f"horizon {horizon} s is shorter than one step dt = {dt} s")
    layers = [(jnp.asarray(W), jnp.asarray(b)) for W, b in relu_layers(net)]
    eb = jnp.asarray(ebar, jnp.float32)
    u_lo = jnp.asarray(dynamics.u_lo, jnp.float32)
    u_hi = jnp.asarray(dynamics.u_hi, jnp.float32)
    n_lo, n_hi = np.asarray(net.u_lo, np.float32), np.asarray(net.u_hi, np.float32)
    u_lo, u_hi = jnp.maximum(u_lo, n_lo), jnp.minimum(u_hi, n_hi)

    def network(x):
        for k, (W, b) in enumerate(layers):
            x = W @ x + b
            if k < len(layers) - 1:
                x = jnp.maximum(x, 0.0)
        return x

    def plant(x, u):
        return -dynamics(x, u, 0.0)

    nn_bounds = irx.crown(network)
    plant_if = irx.natif(plant)

    def F(t, ix):
        ie = irx.interval(ix.lower - eb, ix.upper + eb)  # the perceived box
        iu = nn_bounds(ie)(ie)
        iu = irx.interval(jnp.clip(iu.lower, u_lo, u_hi), jnp.clip(iu.upper, u_lo, u_hi))
        return plant_if(ix, iu)

    E = irx.embed(F)

    def trajectory(z0):
        def step(z, _):
            z = z + dt * E(0.0, z)
            return z, z

        return jnp.concatenate([z0[None], jax.lax.scan(step, z0, None, length=K)[1]], 0)

    run = jax.jit(jax.vmap(trajectory))
    lo = np.asarray(lo, np.float32)
    hi = np.asarray(hi, np.float32)
    if lo.shape != hi.shape or lo.ndim != 2:
        raise ValueError(f"lo and hi must both be (P, n), got {lo.shape} and {hi.shape}")
    if np.any(lo > hi):
        raise ValueError("initial boxes with lo > hi")
    P, n = lo.shape
    out_lo = np.empty((P, K + 1, n), np.float32)
    out_hi = np.empty((P, K + 1, n), np.float32)
    bar = progress_bar((P + batch - 1) // batch, progress, "immrax reachability")
    for s in range(0, P, batch):
        ids = pad_indices(np.arange(s, min(s + batch, P)), batch)  # keep one compiled shape
        m = min(batch, P - s)
        z = np.concatenate([lo[ids], hi[ids]], 1)
        r = np.asarray(run(jnp.asarray(z)))[:m]
        out_lo[s:s + m], out_hi[s:s + m] = r[..., :n], r[..., n:]
        bar.update(1)
    bar.close()
    if not (np.all(np.isfinite(out_lo)) and np.all(np.isfinite(out_hi))):
        raise FloatingPointError("the set-based propagation produced non-finite boxes; reduce dt")
    return out_lo, out_hi


def _axis_range(a, b, lo, h, n, periodic):
    """Node index ranges [i0, i1] whose cells [x_i - h/2, x_i + h/2] meet [a, b], (B,) each.
    Periodic axes return unwrapped indices (the caller wraps)."""
    i0 = np.ceil((a - lo) / h - 0.5 - 1e-9).astype(np.int64)
    i1 = np.floor((b - lo) / h + 0.5 + 1e-9).astype(np.int64)
    if not periodic:
        i0, i1 = np.maximum(i0, 0), np.minimum(i1, n - 1)
    return i0, i1


def rasterise(grid: Grid, lo, hi) -> np.ndarray:
    """Nodes of ``grid`` whose cells meet any box [lo_b, hi_b]: bool array grid.shape.

    lo, hi: (B, ndim), state units. Periodic axes wrap; a box longer than the period covers the axis.
    Boxes are accumulated in a difference array and summed once per axis, so the cost is
    O(B + grid.size) whatever the boxes' sizes.
    """
    lo = np.asarray(lo, np.float64).reshape(-1, grid.ndim)
    hi = np.asarray(hi, np.float64).reshape(-1, grid.ndim)
    if lo.shape != hi.shape:
        raise ValueError(f"lo and hi differ in shape: {lo.shape} vs {hi.shape}")
    if np.any(lo > hi):
        raise ValueError("boxes with lo > hi")
    # per axis: a list of (i0, i1, which box) segments (periodic axes may split in two)
    segs = []
    for d in range(grid.ndim):
        n, h, per = grid.shape[d], grid.spacing[d], grid.is_periodic(d)
        i0, i1 = _axis_range(lo[:, d], hi[:, d], grid.lo[d], h, n, per)
        ids = np.arange(len(lo))
        if not per:
            segs.append([(i0, i1, ids)])
            continue
        full = i1 - i0 + 1 >= n
        s0 = np.where(full, 0, np.mod(i0, n))
        s1 = np.where(full, n - 1, s0 + (i1 - i0))
        wrap = s1 >= n
        parts = [(s0, np.minimum(s1, n - 1), ids)]
        if np.any(wrap):
            parts.append((np.zeros(wrap.sum(), np.int64), s1[wrap] - n, ids[wrap]))
        segs.append(parts)
    D = np.zeros(tuple(s + 1 for s in grid.shape), np.int64)

    def combos(d, chosen):
        if d == grid.ndim:
            yield chosen
            return
        for seg in segs[d]:
            yield from combos(d + 1, chosen + [seg])

    for combo in combos(0, []):
        # boxes present in every chosen axis segment
        keep = np.ones(len(lo), bool)
        masks = []
        for (a, b, ids) in combo:
            m = np.zeros(len(lo), bool)
            m[ids] = True
            keep &= m
            masks.append(m)
        if not keep.any():
            continue
        starts, ends = [], []
        for (a, b, ids), m in zip(combo, masks):
            full_a = np.zeros(len(lo), np.int64)
            full_b = np.zeros(len(lo), np.int64)
            full_a[ids], full_b[ids] = a, b
            starts.append(full_a[keep])
            ends.append(full_b[keep])
        nonempty = np.all([e >= s for s, e in zip(starts, ends)], axis=0)
        starts = [s[nonempty] for s in starts]
        ends = [e[nonempty] for e in ends]
        for corner in itertools.product((0, 1), repeat=grid.ndim):
            idx = tuple(e + 1 if c else s for s, e, c in zip(starts, ends, corner))
            np.add.at(D, idx, (-1) ** sum(corner))
    for d in range(grid.ndim):
        D = np.cumsum(D, axis=d)
    return D[tuple(slice(0, s) for s in grid.shape)] > 0
