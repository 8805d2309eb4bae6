"""Per-node error boxes of a state-dependent bound, and their quantisation into a few levels.

A state-dependent bound ebar(x, t) (``rovercore.state_error``) gives every state its own error
box. A grid node stands for the states around it, so its control set is computed on the sup of
ebar over its *neighbourhood* and over the slice's time interval:

* neighbourhood (``NEIGHBOURHOOD``): the closed box of the grid cells touching the node, i.e.
  x +- one spacing on every axis, cut at the grid's non-periodic faces (states beyond them are
  outside the model) and wrapped on periodic axes (the box around the first node also holds
  the last cell of the period);
* time: slice k < n_times - 1 covers [t_k, t_{k+1}] (the last slice repeats the last
  interval's box, as ``control_set``'s slices do); one time: that instant.

``node_boxes`` computes these boxes with the bound's own sound ``sup_box`` (a GridError on the
verification grid itself by a max filter over each node's 3^n block, the same numbers).

Two ways to bound the controller over them (``control_set`` picks):

* a controller with a per-node method (``Controller.node_range_bounds``: the analytic laws'
  corners or interval inclusion, a table's touched cells and a network's cell bounds by range
  min/max queries over variable windows) takes each node's own box, in one pass;
* otherwise (a table's exact range, a network's "box" methods, a user's own
  ``range_bounds``) ``quantise_up``
  rounds every node's box UP, component by component, to one of a few levels (evenly spaced
  between the smallest and the largest node box of that component), so the nodes share a few
  distinct level boxes: ``range_bounds`` runs once per distinct box over all nodes and each
  node takes the result of its own box (``gather``). Rounding up keeps it sound (a larger box
  holds a larger range); the price is at most one level step per component. Each level box is
  evaluated at every node, so a table's margin must hold the largest box everywhere.
"""

from __future__ import annotations

from dataclasses import dataclass
import jax
import numpy as np
from scipy import ndimage

from .._util import digest
from ..grid import Grid
from ..state_error import GridError, periodic_conflict, uncovered_axis

__all__ = ["node_neighbourhoods", "node_boxes", "quantise_up", "QuantisedBoxes", "StateProvenance",
           "box_chunks", "gather", "NEIGHBOURHOOD", "STATE_LEVELS", "MAX_LEVEL_BOXES"]

NEIGHBOURHOOD = ("the closed box of the grid cells touching the node (x +- one spacing per axis, cut at the "
                 "grid's non-periodic faces, wrapped on periodic axes)")
"""Which states a node's error box is the sup over (``node_boxes``)."""
STATE_LEVELS = 16
"""Default number of levels per error component the node boxes are rounded up to."""
MAX_LEVEL_BOXES = 64
"""Default largest number of distinct level boxes (each costs one ``range_bounds`` pass)."""

# node boxes per sup_box call: bounds memory (a GridError gathers 3^n nodes per box) and gives
# a function bound one compiled program (the last chunk is padded to this size)
_CHUNK = 1 << 15
# floats per array of one range_bounds call (boxes x nodes x controls): a larger set of level
# boxes is bounded in several calls
_FLOATS_PER_CALL = 1 << 24


def node_neighbourhoods(grid: Grid):
    """(lo, hi), each (*grid.shape, n) (state units): the closed box of the cells touching every
    node, x +- spacing per axis, cut at non-periodic faces; on a periodic axis the box is not
    cut (it may reach below ``grid.lo``: ``node_boxes`` wraps it)."""
    x = grid.states(np.float64)
    dx = np.asarray(grid.spacing, float)
    lo, hi = x - dx, x + dx
    for i in range(grid.ndim):
        if not grid.is_periodic(i):
            lo[..., i] = np.maximum(lo[..., i], grid.lo[i])
            hi[..., i] = np.minimum(hi[..., i], grid.hi[i])
    return lo, hi


def _wrapped_pieces(grid: Grid, lo, hi):
    """Boxes (B, n) split at the periodic seams into pieces inside [grid.lo, grid.hi] on every
    periodic axis: (lo, hi, owner) with owner (B',) the box each piece came from."""
    owner = np.arange(len(lo))
    for i in grid.periodic_dims:
        P = grid.hi[i] - grid.lo[i]
        for side in ("below", "above"):
            out = lo[:, i] < grid.lo[i] if side == "below" else hi[:, i] > grid.hi[i]
            if not out.any():
                continue
            plo, phi = lo[out].copy(), hi[out].copy()
            if side == "below":  # the part below lo is the top of the period
                plo[:, i], phi[:, i] = lo[out, i] + P, grid.hi[i]
                lo[out, i] = grid.lo[i]
            else:
                plo[:, i], phi[:, i] = grid.lo[i], hi[out, i] - P
                hi[out, i] = grid.hi[i]
            lo, hi, owner = np.concatenate([lo, plo]), np.concatenate([hi, phi]), np.concatenate([owner, owner[out]])
    return lo, hi, owner


def _check_domain(error, grid: Grid) -> None:
    dlo = np.asarray(error.domain[0], float)
    if dlo.shape != (grid.ndim,):
        raise ValueError(f"the state-dependent error bound has {dlo.shape[0]} state components, the grid "
                         f"{grid.ndim} axes: give one half-width per state component")
    bad = uncovered_axis(error, grid)
    if bad is not None:
        i, a, b, g0, g1 = bad
        raise ValueError(f"the state-dependent error bound's domain [{a:.6g}, {b:.6g}] on axis {i} does not "
                         f"cover the verification grid's [{g0:.6g}, {g1:.6g}]: every node's neighbourhood "
                         f"({NEIGHBOURHOOD}) must lie in it; give the bound on a domain that covers the grid")
    why = periodic_conflict(error, grid)
    if why is not None:
        raise ValueError(why)


def _up32(v) -> np.ndarray:
    """float64 -> float32 rounded up (never below v): the boxes stay upper bounds."""
    v = np.asarray(v, np.float64)
    f = v.astype(np.float32)
    return np.where(f.astype(np.float64) < v, np.nextafter(f, np.float32(np.inf)), f)


def _sup_over(error, lo, hi, t0, t1) -> np.ndarray:
    """sup of ebar over the boxes [lo, hi] (B, n) and [t0, t1], in chunks of ``_CHUNK`` boxes."""
    B, n = lo.shape
    out = np.empty((B, n))
    for s in range(0, B, _CHUNK):
        a, b = lo[s:s + _CHUNK], hi[s:s + _CHUNK]
        k = len(a)
        if k < _CHUNK and B > _CHUNK:  # pad: one shape for every call
            a = np.concatenate([a, np.repeat(a[-1:], _CHUNK - k, 0)])
            b = np.concatenate([b, np.repeat(b[-1:], _CHUNK - k, 0)])
        v = np.asarray(error.sup_box(a, b, t0, t1), float)
        if v.shape != (len(a), n):
            raise ValueError(f"{type(error).__name__}.sup_box returned shape {v.shape}, want ({len(a)}, {n})")
        out[s:s + k] = v[:k]
    if not np.all(np.isfinite(out)) or np.any(out < 0):
        raise ValueError("the state-dependent error bound's sup over a node's neighbourhood is not finite or is "
                         "negative; check the bound (finite, >= 0 on the whole grid)")
    return out


def node_boxes(error, grid: Grid, times) -> np.ndarray:
    """Per node and slice, a sound sup of ebar over the node's neighbourhood and the slice's times.

    Args:
        error: a state-dependent bound (``rovercore.state_error``: ``sup_box``, ``domain``).
        grid: the verification grid (n axes).
        times: forward sample times (n_times,) (s), increasing: slice k < n_times - 1 covers
            [t_k, t_{k+1}], the last repeats the last interval's box; one time: that instant.

    Returns:
        (n_times, *grid.shape, n) float32 half-widths (state units), rounded up from the
        bound's float64 sups. A time-invariant bound gives one computation broadcast to every
        slice (a read-only view).

    The neighbourhood is ``NEIGHBOURHOOD``. ValueError when the bound's domain does not cover
    the grid, its component count differs from the grid's, or its ``at`` disagrees with the
    wrapping on a periodic axis (``state_error.periodic_conflict``).
    """
    times = np.atleast_1d(np.asarray(times, float))
    _check_domain(error, grid)
    n = grid.ndim
    nlo, nhi = node_neighbourhoods(grid)
    lo, hi, owner = _wrapped_pieces(grid, nlo.reshape(-1, n), nhi.reshape(-1, n))
    N = int(np.prod(grid.shape))
    if len(times) == 1 or error.time_invariant:
        intervals = [(float(times[0]), float(times[0]))]
    else:
        intervals = list(zip(times[:-1].tolist(), times[1:].tolist()))
    out = np.empty((len(intervals), N, n), np.float32)
    # a GridError on the verification grid itself: the sup over a node's neighbourhood is the
    # max over its 3^n block of nodes (multilinear between nodes), a separable max filter
    # (edge nodes repeated on bounded axes, wrapped on periodic ones): what sup_box gives, faster
    same_grid = isinstance(error, GridError) and error.grid == grid
    for k, (t0, t1) in enumerate(intervals):
        if same_grid:
            modes = ["wrap" if grid.is_periodic(i) else "nearest" for i in range(n)] + ["nearest"]
            sup = ndimage.maximum_filter(error.node_sup(t0, t1), size=(3,) * n + (1,), mode=modes).reshape(N, n)
        else:
            sup = np.zeros((N, n))
            np.maximum.at(sup, owner, _sup_over(error, lo, hi, t0, t1))
        out[k] = _up32(sup)
    out = out.reshape((len(intervals),) + tuple(grid.shape) + (n,))
    if len(intervals) == 1:
        return np.broadcast_to(out, (len(times),) + out.shape[1:])
    return np.concatenate([out, out[-1:]])  # the last slice: the last interval's box


@dataclass(frozen=True)
class QuantisedBoxes:
    """Node boxes rounded up to levels.

    Attributes:
        boxes: (K, n) float32 distinct level boxes (state units), each >= the node boxes
            mapped to it.
        index: (n_times, *grid.shape) int32: the level box of each node and slice.
        levels: per component the level values (its own count; one level where the
            component does not vary).
        digest: digest of the node boxes (float32) the quantisation was made from.
    """

    boxes: np.ndarray
    index: np.ndarray
    levels: tuple
    digest: str

    @property
    def count(self) -> int:
        """K, the number of distinct level boxes."""
        return len(self.boxes)

    def describe(self) -> dict:
        """Level counts per component, the number of boxes, the largest rounding step, the digest."""
        return {"levels_per_component": [len(v) for v in self.levels], "distinct_boxes": self.count,
                "largest_step": [float(np.max(np.diff(v))) if len(v) > 1 else 0.0 for v in self.levels],
                "node_boxes_digest": self.digest}


def _levels(vals: np.ndarray, L: int) -> np.ndarray:
    lo, hi = float(vals.min()), float(vals.max())
    if hi <= lo or L < 2:
        return np.array([hi], np.float32)
    lev = _up32(lo + (hi - lo) * np.arange(L) / (L - 1))
    lev[-1] = np.float32(hi)  # hi is already a float32 value: the top level is exactly the largest box
    return lev


def _round_up(vals: np.ndarray, lev: np.ndarray) -> np.ndarray:
    """Index of the smallest level >= each value (vals float32, lev increasing float32)."""
    return np.searchsorted(lev, vals, side="left").astype(np.int64)


def quantise_up(boxes, levels: int = STATE_LEVELS, max_boxes: int = MAX_LEVEL_BOXES) -> QuantisedBoxes:
    """Round every node box (n_times, *shape, n) up to ``levels`` evenly spaced levels per
    component (from its smallest to its largest value; one level where it is constant).

    If more than ``max_boxes`` distinct level boxes occur, the levels are made coarser (one
    fewer per component at a time, down to 2) until they fit; the result may still exceed
    ``max_boxes`` with 2 levels (at most 2^n boxes). Returns ``QuantisedBoxes``.
    """
    if int(levels) < 1 or int(max_boxes) < 1:
        raise ValueError(f"levels and max_boxes must be positive integers, got {levels} and {max_boxes}")
    b = np.asarray(boxes, np.float32)
    n = b.shape[-1]
    flat = b.reshape(-1, n)
    dig = digest(b)
    L = int(levels)
    while True:
        levs = [_levels(flat[:, i], L) for i in range(n)]
        idx = [_round_up(flat[:, i], levs[i]) for i in range(n)]
        radix = [len(v) for v in levs]
        if float(np.prod(radix, dtype=float)) < 2.0 ** 62:
            code = np.zeros(len(flat), np.int64)
            for i in range(n):
                code = code * radix[i] + idx[i]
            if np.prod(radix, dtype=float) <= 1 << 22:
                present = np.flatnonzero(np.bincount(code, minlength=int(np.prod(radix))))
                inv = np.searchsorted(present, code)
                uniq = present
            else:
                uniq, inv = np.unique(code, return_inverse=True)
        else:
            rows, inv = np.unique(np.stack(idx, 1), axis=0, return_inverse=True)
            uniq = rows
        if len(uniq) <= max_boxes or L <= 2:
            break
        L -= 1
    # decode the distinct codes back into per-component level indices
    if np.ndim(uniq) == 2:
        comps = [uniq[:, i] for i in range(n)]
    else:
        comps, rest = [], np.asarray(uniq, np.int64)
        for i in reversed(range(n)):
            comps.append(rest % radix[i])
            rest = rest // radix[i]
        comps = comps[::-1]
    level_boxes = np.stack([levs[i][comps[i]] for i in range(n)], -1).astype(np.float32)
    index = np.asarray(inv, np.int32).reshape(b.shape[:-1])
    return QuantisedBoxes(level_boxes, index, tuple(levs), dig)


def box_chunks(count: int, nodes: int, m: int):
    """Ranges (k0, k1) of level boxes for one ``range_bounds`` call each: about
    ``_FLOATS_PER_CALL`` floats per returned array."""
    per = max(1, _FLOATS_PER_CALL // max(1, nodes * m))
    return [(k0, min(count, k0 + per)) for k0 in range(0, count, per)]


def gather(index, k0: int, lo_part, hi_part, out_lo, out_hi) -> None:
    """Write into ``out_lo``/``out_hi`` (n_times, N, m) the bounds of the nodes whose level box is
    one of k0 .. k0 + K - 1: ``lo_part``, ``hi_part`` (K, N, m) computed on those boxes;
    ``index`` (n_times, N). One vectorised pass per slice (no loop over nodes)."""
    K = lo_part.shape[0]
    for t in range(index.shape[0]):
        it = index[t]
        nodes = np.flatnonzero((it >= k0) & (it < k0 + K))
        if nodes.size:
            rows = it[nodes] - k0
            out_lo[t, nodes] = lo_part[rows, nodes]
            out_hi[t, nodes] = hi_part[rows, nodes]


@dataclass(frozen=True)
class StateProvenance:
    """Which error box each node's control box was computed on, and the inner estimates.

    Attributes:
        boxes: (K, n) the level boxes (``QuantisedBoxes.boxes``).
        index: (n_times, *grid.shape) the level box of each node and slice.
        parts: ((k0, provenance), ...) the provenance ``range_bounds`` returned for the
            level boxes k0, k0 + 1, ... (its own slice index j stands for box k0 + j).
        levels: ``QuantisedBoxes.describe()``.
    """

    boxes: np.ndarray
    index: np.ndarray
    parts: tuple
    levels: dict

    def ebar(self, node, slice_index: int) -> np.ndarray:
        """The error box (n,) the control box of grid node index ``node`` at slice ``slice_index``
        holds the range over."""
        return np.asarray(self.boxes[int(self.index[(int(slice_index),) + tuple(node)])], float)

    def estimate(self, node, slice_index: int, component: int = 0, which: str = "lo") -> np.ndarray:
        """The estimate x_hat (n,) attaining the extreme, from the inner provenance (a table's:
        ``TableProvenance.estimate``); AttributeError where the inner one has no ``estimate``."""
        k = int(self.index[(int(slice_index),) + tuple(node)])
        for k0, prov in reversed(self.parts):
            if k >= k0:
                if not callable(getattr(prov, "estimate", None)):
                    raise AttributeError("this controller's range bounds keep no estimates (provenance "
                                         f"{type(prov).__name__})")
                return prov.estimate(node, k - k0, component, which)
        raise IndexError(f"no level box {k}")

    def as_json(self) -> dict:
        """A JSON summary for stored sets (``to_arrays``): the levels and boxes, and the inner
        provenances when they are JSON themselves; TypeError where they are not (a table's:
        recompute instead of storing)."""
        inner = []
        for k0, prov in self.parts:
            if prov is not None and not isinstance(prov, dict):
                raise TypeError(f"only JSON provenance can be stored, not {type(prov).__name__}; recompute table "
                                "control sets (they are cheap) instead of storing them")
            if isinstance(prov, dict) and any(isinstance(v, (np.ndarray, jax.Array)) for v in prov.values()):
                raise TypeError("the corner provenance holds arrays; recompute the control set instead of storing it")
            inner.append({"first_box": int(k0), "provenance": prov})
        return {"state_dependent": {"levels": self.levels, "boxes": np.asarray(self.boxes, float).tolist()},
                "parts": inner}

