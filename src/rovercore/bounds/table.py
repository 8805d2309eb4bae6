"""Exact range of a table's multilinear interpolant over error boxes, on a grid.

Inside one table cell the interpolant is multilinear, so over the part of a box that
lies in that cell its extremes sit at that part's corners. On each axis those corners
take few coordinates: the box's two edges and the table nodes strictly inside the box.
The exact range over the whole box is therefore the min/max of the interpolant over
the product of those per-axis candidates (at most (2 + nodes inside) per axis).

The product is evaluated separably: on each axis the candidates are "interior nodes"
(the table itself) or "edge" (a blend of the two nodes around the edge), so one pass
per axis expands an array into three (table, lower edge, upper edge), the last axis
contracts at once, and each axis then contracts min(lower edge, interior nodes, upper
edge) on the way back: 3^n small passes, no per-node Python. The blends must all
happen before the minimum over any axis (a minimum does not commute with a blend along
another axis), which the recursion guarantees.

This is the range over the box itself, tighter than the min/max over the nodes of the
touched cells (``touched_range_bounds``, the tables' default), which reaches up to one
cell past the box on every axis. Hand-written because no installed package computes exact ranges
of multilinear interpolants over boxes (scipy's filters work on nodes, not on the
interpolant, and are NumPy-only).
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..grid import Grid
from .range import RangeBounds
from .window import axis_windows, table_domain_error, variable_window_extremes, windowed_bounds

__all__ = ["AxisPlan", "axis_plan", "interpolant_range", "residue_classes", "interpolant_extreme_estimate",
           "interpolant_extreme_error", "plan_widths", "box_widths", "padded_table", "box_argmin",
           "table_windows", "table_range", "table_extreme_estimate", "TableProvenance", "touched_range_bounds",
           "touched_node_bounds", "exact_range_bounds", "TOUCHED_METHOD", "EXACT_METHOD"]

TOUCHED_METHOD = "table: min/max over the nodes of the touched cells (sound for the interpolant)"
"""The method label of ``touched_range_bounds``."""
EXACT_METHOD = "table: exact range of the interpolant over the box"
"""The method label of ``exact_range_bounds``."""

# a box edge within this fraction of a cell of a node is taken to lie on it (float32 error
# bounds carry that much round-off); the node is then a candidate too, which is harmless
_SNAP = 1e-6


class AxisPlan:
    """Per query node on one axis: the two edge blends and the interior-node window.

    Attributes (numpy, length n_query unless noted): ``lo_j``, ``lo_w``, ``hi_j``,
    ``hi_w`` (edge = (1 - w) * T[j] + w * T[j + 1], on the table padded by ``_pad``);
    ``inner`` (n_query, width) table indices of the nodes inside the box and
    ``inner_ok`` (n_query, width) which of them count. ``run``: every index array steps by
    one node per query (aligned grids), so the program slices instead of gathering.
    """

    def __init__(self, lo_j, lo_w, hi_j, hi_w, inner, inner_ok):
        self.lo_j, self.lo_w, self.hi_j, self.hi_w = lo_j, lo_w, hi_j, hi_w
        self.inner, self.inner_ok = inner, inner_ok
        step = np.arange(len(lo_j))
        self.run = bool(all(np.array_equal(a - a[0], step) for a in (lo_j, hi_j))
                        and np.array_equal(inner - inner[:1], np.broadcast_to(step[:, None], inner.shape)))

    @property
    def width(self) -> int:
        """The interior window width (nodes)."""
        return self.inner.shape[1]

    def subset(self, idx) -> "AxisPlan":
        """The plan of the queries ``idx`` only."""
        return AxisPlan(self.lo_j[idx], self.lo_w[idx], self.hi_j[idx], self.hi_w[idx], self.inner[idx],
                        self.inner_ok[idx])

    def arrays(self):
        """The plan as JAX arrays for ``_range`` (scalar starts when ``run``: slices)."""
        if self.run:
            return (jnp.int32(self.lo_j[0]), jnp.asarray(self.lo_w, jnp.float32), jnp.int32(self.hi_j[0]),
                    jnp.asarray(self.hi_w, jnp.float32), jnp.int32(self.inner[0, 0]), jnp.asarray(self.inner_ok))
        return (jnp.asarray(self.lo_j, jnp.int32), jnp.asarray(self.lo_w, jnp.float32),
                jnp.asarray(self.hi_j, jnp.int32), jnp.asarray(self.hi_w, jnp.float32),
                jnp.asarray(self.inner, jnp.int32), jnp.asarray(self.inner_ok))


def _edge(s):
    """(j, w) with position s (in cells) = j + w, 0 <= w < 1 (snapped onto near nodes)."""
    j = np.floor(s + _SNAP).astype(np.int64)
    return j, np.clip(s - j, 0.0, 1.0)


def axis_plan(query_axis, table_lo: float, table_dx: float, n_table: int, ebar: float, periodic: bool,
              axis: int, width: int | None = None) -> AxisPlan:
    """The candidates of the boxes [x - ebar, x + ebar] around ``query_axis`` (n_query,) on a
    table axis (first node ``table_lo``, spacing ``table_dx``, ``n_table`` nodes).

    Indices refer to the table padded by ``_pad`` (periodic axes: two more periods, so they
    are in [0, 3 n_table); others: copies of the last node). ``width``: the interior window
    width to pad to (default: the largest needed), so slices with different ebar can share
    one compiled program. Raises where a box leaves a non-periodic table axis.
    """
    x = np.asarray(query_axis, float)
    nq = len(x)
    period = n_table * table_dx
    if periodic and 2 * ebar >= period:
        # the box covers the whole period: every node is a candidate (edges: any node)
        first = np.zeros(nq, np.int64)
        count = np.full(nq, n_table)
        s_lo = s_hi = np.arange(nq, dtype=float)
    else:
        s_lo = (x - ebar - table_lo) / table_dx
        s_hi = (x + ebar - table_lo) / table_dx
        if not periodic and (s_lo.min() < -_SNAP or s_hi.max() > n_table - 1 + _SNAP):
            bad = x[(s_lo < -_SNAP) | (s_hi > n_table - 1 + _SNAP)][0]
            raise table_domain_error(axis, bad, ebar, table_lo, table_lo + (n_table - 1) * table_dx)
        first = np.ceil(s_lo - _SNAP).astype(np.int64)
        count = np.maximum(np.floor(s_hi + _SNAP).astype(np.int64) - first + 1, 0)
    need = max(int(count.max()), 1)
    width = need if width is None else width
    if width < need:
        raise ValueError(f"axis {axis}: width {width} < {need} interior nodes needed")
    lo_j, lo_w = _edge(s_lo)
    hi_j, hi_w = _edge(s_hi)
    inner = first[:, None] + np.arange(width)[None, :]
    ok = np.arange(width)[None, :] < count[:, None]
    if periodic:
        # shift by whole periods into [0, n): the runs then stay inside the padded table
        shift = n_table * np.floor_divide(min(lo_j.min(), first.min()), n_table)
        lo_j, hi_j, inner = lo_j - shift, hi_j - shift, inner - shift
        # queries span less than a period and boxes less than a period, so three periods hold them
        assert max(lo_j.max(), hi_j.max()) + 1 < 3 * n_table and inner.max() < 3 * n_table
    else:
        lo_j, hi_j = np.clip(lo_j, 0, n_table - 1), np.clip(hi_j, 0, n_table - 1)
    return AxisPlan(lo_j, lo_w, hi_j, hi_w, inner, ok)


def _pad(v, axis: int, width: int, periodic: bool):
    """The table along ``axis`` with what the plans may read past its end: two more periods on
    a periodic axis, else ``width + 1`` copies of the last node (read with weight 0 or masked)."""
    if periodic:
        return jnp.concatenate([v, v, v], axis=axis)
    last = jax.lax.slice_in_dim(v, v.shape[axis] - 1, v.shape[axis], axis=axis)
    return jnp.concatenate([v] + [last] * (width + 1), axis=axis)


def plan_widths(table_grid: Grid, grid: Grid, ebars) -> tuple[int, ...]:
    """The largest interior width per axis over the slices ``ebars`` (n_times, n)."""
    return tuple(max(p.width for p in ps) for ps in zip(*(_plans(table_grid, grid, e) for e in ebars)))


def _read(v, j, nq, axis, run):
    """v[j] along axis: a slice of nq entries from j when ``run``, else a gather."""
    if run:
        return jax.lax.dynamic_slice_in_dim(v, j, nq, axis=axis)
    return jnp.take(v, j, axis=axis)


def _blend(v, j, w, axis, nq, run):
    wshape = (1,) * axis + (-1,) + (1,) * (v.ndim - axis - 1)
    a = _read(v, j, nq, axis, run)
    b = _read(v, j + 1, nq, axis, run)
    return a + w.reshape(wshape) * (b - a)


def _contract(parts, inner, ok, axis, kind, run):
    """min (or max) of the lower edge, the interior nodes and the upper edge along ``axis``."""
    t, lo, hi = parts
    op = jnp.minimum if kind == "min" else jnp.maximum
    fill = jnp.inf if kind == "min" else -jnp.inf
    out = op(lo, hi)
    nq, width = ok.shape
    okshape = (1,) * axis + (nq,) + (1,) * (t.ndim - axis - 1)
    for i in range(width):
        g = _read(t, inner + i, nq, axis, True) if run else jnp.take(t, inner[:, i], axis=axis)
        out = op(out, jnp.where(ok[:, i].reshape(okshape), g, fill))
    return out


@functools.partial(jax.jit, static_argnames=("periodic", "runs", "widths"))
def _range(table, plans, periodic, runs, widths):
    """(lo, hi) of the interpolant of ``table`` (*T, m) over each query's box."""
    d = len(plans)

    def rec(v, k):
        if k == d:
            return v, v
        lo_j, lo_w, hi_j, hi_w, inner, ok = plans[k]
        nq = ok.shape[0]
        v = _pad(v, k, widths[k], periodic[k])
        parts = (v, _blend(v, lo_j, lo_w, k, nq, runs[k]), _blend(v, hi_j, hi_w, k, nq, runs[k]))
        res = [rec(p, k + 1) for p in parts]
        return (_contract([r[0] for r in res], inner, ok, k, "min", runs[k]),
                _contract([r[1] for r in res], inner, ok, k, "max", runs[k]))

    return rec(table, 0)


def _check_axes(table_grid: Grid, grid: Grid) -> None:
    """Refuse a table grid whose axes do not match the verification grid's: the same number
    of axes, the same periodic axes, and the same period on each (ValueError naming the axis)."""
    if table_grid.ndim != grid.ndim:
        raise ValueError(f"the table has {table_grid.ndim} axes, the verification grid {grid.ndim}")
    for k in range(grid.ndim):
        if grid.is_periodic(k) != table_grid.is_periodic(k):
            raise ValueError(f"axis {k} is periodic on one grid and not on the other")
        if table_grid.is_periodic(k) and not np.isclose(table_grid.hi[k] - table_grid.lo[k],
                                                        grid.hi[k] - grid.lo[k]):
            raise ValueError(f"axis {k}: periodic axes of the table and the grid need the same period")


def _plans(table_grid: Grid, grid: Grid, ebar, widths=None):
    _check_axes(table_grid, grid)
    plans = []
    for k in range(grid.ndim):
        plans.append(axis_plan(grid.axes[k], table_grid.lo[k], table_grid.spacing[k], table_grid.shape[k],
                               float(ebar[k]),
                               table_grid.is_periodic(k), k, None if widths is None else widths[k]))
    return plans


def interpolant_range(controller, grid: Grid, ebar, u_lo, u_hi, widths=None):
    """Exact range (lo, hi), each (*grid.shape, m), of a TabulatedController's interpolant
    over x + [-ebar, ebar] at every node x of ``grid``, clamped to [u_lo, u_hi].

    ``widths``: per-axis interior widths to pad to (see ``axis_plan``; one compiled program
    for all slices when they are the largest over the slices)."""
    table_grid = controller.grid
    plans = _plans(table_grid, grid, np.asarray(ebar, float), widths)
    periodic = tuple(table_grid.is_periodic(k) for k in range(table_grid.ndim))
    widths = tuple(p.width for p in plans)

    def one(ps):
        return _range(controller.table, tuple(p.arrays() for p in ps), periodic, tuple(p.run for p in ps), widths)

    classes = [residue_classes(p) for p in plans]
    if all(c is not None for c in classes) and any(len(c) > 1 for c in classes):
        # a grid r times finer than the table: every r-th node steps by one table node, so each
        # residue class slices instead of gathering over the whole grid (far slower)
        m = controller.m
        lo, hi = np.empty(grid.shape + (m,), np.float32), np.empty(grid.shape + (m,), np.float32)
        for combo in itertools.product(*classes):
            part_lo, part_hi = one([p.subset(idx) for p, idx in zip(plans, combo)])
            lo[np.ix_(*combo)], hi[np.ix_(*combo)] = np.asarray(part_lo), np.asarray(part_hi)
        lo, hi = jnp.asarray(lo), jnp.asarray(hi)
    else:
        lo, hi = one(plans)
    return jnp.clip(lo, u_lo, u_hi), jnp.clip(hi, u_lo, u_hi)


def residue_classes(plan: AxisPlan, max_ratio: int = 8):
    """Query indices split into classes i = c (mod r) on each of which ``plan`` runs (slices):
    one class for an aligned grid, r for a grid r <= ``max_ratio`` times finer; None if no r does."""
    nq = len(plan.lo_j)
    for r in range(1, min(max_ratio, nq) + 1):
        classes = [np.arange(c, nq, r) for c in range(r)]
        if all(plan.subset(idx).run for idx in classes):
            return classes
    return None


def interpolant_extreme_error(controller, x, ebar, component: int = 0, which: str = "lo",
                              widths=None) -> np.ndarray:
    """The error e (n,), |e| <= ebar, where component ``component`` of the interpolant at x + e
    is smallest ("lo") or largest ("hi"). ``widths``: ``box_widths`` of the largest box the
    caller will ask about (one compiled program for all of them; default: this box's)."""
    if which not in ("lo", "hi"):
        raise ValueError(f"which must be 'lo' or 'hi', got {which!r}")
    ebar = np.asarray(ebar, float)
    need = box_widths(controller.grid, ebar)
    widths = need if widths is None else tuple(widths)
    if any(w < k for w, k in zip(widths, need)):
        raise ValueError(f"widths {widths} are smaller than this box needs ({need})")
    c = np.zeros(controller.m, np.float32)
    c[component] = 1.0 if which == "lo" else -1.0
    return np.asarray(_extreme_search(controller, jnp.asarray(x, jnp.float32), jnp.asarray(ebar, jnp.float32),
                                      jnp.asarray(c), widths), float)


@functools.partial(jax.jit, static_argnames=("widths",))
def _extreme_search(controller, x, ebar, c, widths):
    """``box_argmin`` of a table controller (a pytree argument: one program per grid, table
    shape and box widths, whatever the table's numbers)."""
    return box_argmin(controller, padded_table(controller), x, ebar, c, widths)


def interpolant_extreme_estimate(controller, x, ebar, component: int = 0, which: str = "lo",
                                 widths=None) -> np.ndarray:
    """The estimate x_hat = x + e (n,) of ``interpolant_extreme_error``: the exact provenance
    of ``interpolant_range``."""
    return np.asarray(x, float) + interpolant_extreme_error(controller, x, ebar, component, which, widths)


def box_widths(table_grid: Grid, ebar_max) -> tuple[int, ...]:
    """Per axis, the most table nodes a box of half-widths ``ebar_max`` (n,) holds inside."""
    return tuple(int(np.floor(2 * float(ebar_max[k]) / table_grid.spacing[k] + 2 * _SNAP)) + 1
                 for k in range(table_grid.ndim))


def padded_table(controller):
    """The table with two more periods on periodic axes (what ``box_argmin`` reads)."""
    t = controller.table
    for k in controller.grid.periodic_dims:
        t = _pad(t, k, 0, True)
    return t


def box_argmin(controller, table2, x, ebar, c, widths, u_lo=None, u_hi=None):
    """The error e (n,) in |e| <= ebar minimising c . clip(pi(x + e)) for a table's
    interpolant pi, by enumerating the box's candidates (traceable, fixed shapes).

    Exact for a scalar control (clipping is monotone); for several controls the best
    candidate, a good but not necessarily optimal error. ``table2``: ``padded_table``;
    ``widths``: ``box_widths`` of the largest ebar it will see; ``c``: (m,).
    Candidates off a non-periodic table axis are skipped (e = 0 if none is left).
    """
    table_grid = controller.grid
    n = table_grid.ndim
    # a periodic axis never needs more than its N nodes inside (a box wider than the period
    # holds them all, and its edges then add nothing); on other axes the block of nodes read
    # is at most the whole table
    widths = tuple(min(w, table_grid.shape[k]) if table_grid.is_periodic(k) else w for k, w in enumerate(widths))
    sizes = tuple(widths[k] + 2 if table_grid.is_periodic(k) else min(widths[k] + 2, table_grid.shape[k])
                  for k in range(n))
    block_start, weights, pos, valid = [], [], [], []
    for k in range(n):
        h, lo0, N = table_grid.spacing[k], table_grid.lo[k], table_grid.shape[k]
        L = sizes[k]
        s_x = (x[k] - lo0) / h
        s_lo, s_hi = s_x - ebar[k] / h, s_x + ebar[k] / h
        first = jnp.ceil(s_lo - _SNAP)
        count = jnp.floor(s_hi + _SNAP) - first + 1
        inner = first + jnp.arange(widths[k], dtype=x.dtype)
        p = jnp.concatenate([s_lo[None], inner, s_hi[None]])  # candidate positions (cells)
        pos.append(p - s_x)  # the errors they stand for (in cells), before any shift by periods
        ok = jnp.concatenate([jnp.ones(1, bool), jnp.arange(widths[k]) < count, jnp.ones(1, bool)])
        base = jnp.floor(s_lo + _SNAP)
        if table_grid.is_periodic(k):
            wrapped = jnp.mod(base, N)
            p = p - (base - wrapped)  # the same points, whole periods over
            base = wrapped
            ok = ok & (p - base >= -_SNAP) & (p - base <= L - 1 + _SNAP)  # edges past a whole period
        else:
            ok = ok & (p >= -_SNAP) & (p <= N - 1 + _SNAP)
            base = jnp.clip(base, 0, N - L)
        local = p - base
        j = jnp.clip(jnp.floor(local + _SNAP), 0, L - 2)
        w = jnp.clip(local - j, 0.0, 1.0)
        cols = jnp.arange(L, dtype=x.dtype)
        W = jnp.where(cols[None] == j[:, None], 1.0 - w[:, None], 0.0) + jnp.where(cols[None] == j[:, None] + 1,
                                                                                   w[:, None], 0.0)
        block_start.append(base.astype(jnp.int32))
        weights.append(W)
        valid.append(ok)
    block = jax.lax.dynamic_slice(table2, tuple(block_start) + (jnp.int32(0),), sizes + (table2.shape[-1],))
    vals = block
    for k in range(n):  # apply W_k along axis k: (c_k, L_k) x block
        vals = jnp.moveaxis(jnp.tensordot(weights[k], vals, axes=([1], [k])), 0, k)
    if u_lo is not None:
        vals = jnp.clip(vals, u_lo, u_hi)
    score = vals @ c
    mask = valid[0]
    for k in range(1, n):
        mask = mask[..., None] & valid[k].reshape((1,) * k + (-1,))
    score = jnp.where(mask, score, jnp.inf)
    flat = jnp.argmin(score.reshape(-1))
    idx = jnp.unravel_index(flat, score.shape)
    e = jnp.stack([jnp.clip(pos[k][idx[k]] * table_grid.spacing[k], -ebar[k], ebar[k]) for k in range(n)])
    return jnp.where(jnp.isfinite(score.reshape(-1)[flat]), e, jnp.zeros_like(e))


# ---------------------------------------------------------------- touched cells
def table_windows(table_grid: Grid, grid: Grid, ebar):
    """Per-axis window starts (table indices, numpy (grid.shape[k],)) and lengths (a tuple of
    ints) for the boxes x +- ebar (ebar (n,)) around ``grid``'s nodes on the table's grid."""
    _check_axes(table_grid, grid)
    starts, lengths = [], []
    for k in range(grid.ndim):
        st, L = axis_windows(grid.axes[k], table_grid.lo[k], table_grid.spacing[k], table_grid.shape[k],
                             float(ebar[k]), table_grid.is_periodic(k), k)
        if table_grid.is_periodic(k) and L >= table_grid.shape[k]:
            st, L = np.zeros_like(st), table_grid.shape[k]  # a window as wide as the period sees every node
        starts.append(st)
        lengths.append(int(L))
    return starts, tuple(lengths)


def table_range(controller, starts, lengths, u_lo, u_hi):
    """Bounds lo, hi (*grid.shape, m) of a table's interpolant over the error boxes given by
    windows (``table_windows``), clamped to [u_lo, u_hi] (m,)."""
    table_grid = controller.grid
    return windowed_bounds(controller.table, controller.table, starts, lengths,
                           tuple(table_grid.is_periodic(k) for k in range(table_grid.ndim)), u_lo, u_hi)


def touched_range_bounds(controller, grid: Grid, ebars, u_lo, u_hi) -> RangeBounds:
    """Min/max over the nodes of every table cell each box x +- ebar touches, for the boxes
    ``ebars`` (n_boxes, n) at every node of ``grid``: sound for the interpolant, up to one
    cell wider than the box (``exact`` False); provenance a ``TableProvenance``."""
    cache = {}  # slices with the same windows share one computation
    los, his = [], []
    for e in ebars:
        starts, lengths = table_windows(controller.grid, grid, e)
        key = (tuple(s.tobytes() for s in starts), lengths)
        if key not in cache:
            cache[key] = table_range(controller, starts, lengths, u_lo, u_hi)
        los.append(cache[key][0])
        his.append(cache[key][1])
    return RangeBounds(jnp.stack(los), jnp.stack(his), exact=False, method=TOUCHED_METHOD,
                       provenance=TableProvenance(controller, grid, np.asarray(ebars, float)))


def _node_windows(table_grid: Grid, grid: Grid, boxes):
    """Per axis, the first and last table node (N,) of the cells each node's own box touches
    (``boxes`` (N, n)); on a periodic axis unwrapped (``variable_window_extremes`` wraps them)
    and the whole period where the box covers it. Raises where a box leaves a
    non-periodic table axis (the message of ``axis_windows``)."""
    _check_axes(table_grid, grid)
    states = grid.states(np.float64).reshape(-1, grid.ndim)
    firsts, lasts = [], []
    for k in range(grid.ndim):
        lo0, dx, N = table_grid.lo[k], table_grid.spacing[k], table_grid.shape[k]
        x, e = states[:, k], np.asarray(boxes[:, k], float)
        # box edges within 1e-6 of a cell of a node lie on it (as ``axis_windows``)
        j_lo = np.floor((x - e - lo0) / dx + 1e-6).astype(np.int64)
        j_hi = np.maximum(np.ceil((x + e - lo0) / dx - 1e-6).astype(np.int64), j_lo)
        if table_grid.is_periodic(k):
            whole = j_hi - j_lo + 1 >= N
            j_lo, j_hi = np.where(whole, 0, j_lo), np.where(whole, N - 1, j_hi)
        elif j_lo.min() < 0 or j_hi.max() > N - 1:
            bad = (j_lo < 0) | (j_hi > N - 1)
            i = int(np.flatnonzero(bad)[0])
            raise table_domain_error(k, x[i], e[i], lo0, lo0 + (N - 1) * dx)
        firsts.append(j_lo)
        lasts.append(j_hi)
    return firsts, lasts


def touched_node_bounds(controller, grid: Grid, boxes, u_lo, u_hi) -> RangeBounds:
    """``touched_range_bounds`` with every node's own box: ``boxes`` (n_slices, *grid.shape, n).

    The touched cells' nodes of each node's box (``_node_windows``), by range min/max queries
    (``window.variable_window_extremes``): the same bounds as the touched windows of each
    node's box, without a pass per box; provenance a ``TableProvenance`` of the boxes."""
    table_grid = controller.grid
    n = grid.ndim
    N = int(np.prod(grid.shape))
    periodic = tuple(table_grid.is_periodic(k) for k in range(n))
    los, his = [], []
    for b in np.asarray(boxes, float):
        firsts, lasts = _node_windows(table_grid, grid, b.reshape(N, n))
        lo, hi = variable_window_extremes(controller.table, controller.table, firsts, lasts, periodic)
        m = lo.shape[-1]
        los.append(np.clip(lo, np.asarray(u_lo), np.asarray(u_hi)).reshape(grid.shape + (m,)))
        his.append(np.clip(hi, np.asarray(u_lo), np.asarray(u_hi)).reshape(grid.shape + (m,)))
    return RangeBounds(jnp.asarray(np.stack(los)), jnp.asarray(np.stack(his)), exact=False, method=TOUCHED_METHOD,
                       provenance=TableProvenance(controller, grid, np.asarray(boxes, float)))


def exact_range_bounds(controller, grid: Grid, ebars, u_lo, u_hi, progress: bool = True) -> RangeBounds:
    """The exact range of the table's interpolant over each box of ``ebars`` (n_boxes, n) at
    every node of ``grid`` (``interpolant_range``; ``exact`` True); provenance a
    ``TableProvenance`` searching the box exactly."""
    widths = plan_widths(controller.grid, grid, ebars)  # one compiled program for all slices
    cache = {}
    los, his = [], []
    for e in tqdm(ebars, desc="exact table range (time slices)", delay=2.0, leave=False, disable=not progress):
        k = np.asarray(e, np.float64).tobytes()
        if k not in cache:
            cache[k] = interpolant_range(controller, grid, e, u_lo, u_hi, widths)
        los.append(cache[k][0])
        his.append(cache[k][1])
    return RangeBounds(jnp.stack(los), jnp.stack(his), exact=True, method=EXACT_METHOD,
                       provenance=TableProvenance(controller, grid, np.asarray(ebars, float), exact=True))


@dataclass(frozen=True)
class TableProvenance:
    """Which table node (which estimate x_hat) attains each extreme, found on demand.

    The windows are recomputed for one node and searched exactly, so storing a full
    argmin array for every slice is not needed.

    Attributes:
        controller: the TabulatedController.
        grid: the verification grid.
        ebars: (n_times, n) the error boxes of the slices (state units), or
            (n_times, *grid.shape, n) one box per node and slice (``touched_node_bounds``).
        exact: the extremes of the interpolant over the box, not the touched nodes.
    """

    controller: Any
    grid: Grid
    ebars: np.ndarray
    exact: bool = False

    def estimate(self, node, slice_index: int, component: int = 0, which: str = "lo") -> np.ndarray:
        """The estimate x_hat (n,) holding the min ("lo") or max ("hi") for a grid node index:
        a table node of a touched cell, or with ``exact`` the extreme point in the box."""
        x = np.array([self.grid.axes[k][i] for k, i in enumerate(node)])
        ebars = np.asarray(self.ebars)
        e = ebars[slice_index]
        if e.ndim > 1:  # one box per node
            e = e[tuple(node)]
        if self.exact:
            # the largest slice's box sizes the search: one compiled program for every call
            widths = box_widths(self.controller.grid, ebars.reshape(-1, ebars.shape[-1]).max(0))
            return interpolant_extreme_estimate(self.controller, x, e, component, which, widths)
        return table_extreme_estimate(self.controller, x, e, component, which)


def table_extreme_estimate(controller, x, ebar, component: int = 0, which: str = "lo") -> np.ndarray:
    """The table node x_hat (n,) of a touched cell of x +- ebar (x, ebar (n,)) holding the min
    ("lo") or max ("hi") of the table's component ``component``."""
    table_grid = controller.grid
    idx = []
    for k in range(table_grid.ndim):
        st, L = axis_windows(np.asarray(x[k:k + 1], float), table_grid.lo[k], table_grid.spacing[k],
                             table_grid.shape[k], float(ebar[k]), table_grid.is_periodic(k), k)
        periodic = table_grid.is_periodic(k)
        js = st[0] + np.arange(min(L, table_grid.shape[k]) if periodic else L)
        idx.append(np.mod(js, table_grid.shape[k]) if periodic else js)
    block = np.asarray(controller.table)[np.ix_(*idx)][..., component]
    flat = int(block.argmin() if which == "lo" else block.argmax())
    local = np.unravel_index(flat, block.shape)
    return np.array([table_grid.axes[k][idx[k][local[k]]] for k in range(len(idx))])
