"""Control sets of neural-network controllers: bound every grid cell once, then window.

The error box around a node touches a block of grid cells whose extent depends only
on ebar(t). So each cell of the grid (plus a margin as wide as the largest error) is
bounded once by CROWN, and the control set at each time is the min/max over the cells
each box touches (the separable window of ``window.py``). A time-invariant network
needs one bound pass for all time slices; cells are much smaller than error boxes,
so the union of cell bounds is far tighter than one CROWN call on the whole box.
Along an axis whose error is zero the "cells" are the nodes themselves.

``method="box"`` is the paper's way, one CROWN (or IBP) call per node and time on the
whole error box, kept for comparison.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from .. import parallel
from ..grid import Grid
from . import lirpa, nn
from .range import RangeBounds
from .window import variable_window_extremes, windowed_bounds

__all__ = ["nn_control_slices", "cell_axis", "box_control_slices", "network_range_bounds", "network_node_bounds",
           "METHODS", "ENGINES"]

METHODS = ("cells", "box", "cells+box")
"""How a network's control set is bounded (``network_range_bounds``'s ``method``)."""
ENGINES = ("crown", "crown_ibp", "ibp", "auto_lirpa")
"""The bound engines (``bound``): ``bounds.nn``'s CROWN, CROWN-IBP and IBP, and auto_LiRPA's CROWN."""


def cell_axis(grid: Grid, k: int, emax: float, subdivision: int = 1, wrap: bool | None = None):
    """(c0, width, n_cells): cells of axis k covering the domain plus a margin of emax.

    Cells are the grid cells split ``subdivision`` times along the axis (boundaries on
    the nodes). Zero error: the nodes themselves (width 0). A periodic axis wraps when
    ``wrap`` (default: the grid's periodicity); a network that is not periodic in that
    input must not wrap (net(theta - 0.1) is not net(theta + 2 pi - 0.1)), so its cells
    extend past the domain like a bounded axis.
    """
    wrap = grid.is_periodic(k) if wrap is None else bool(wrap)
    n, lo, dx = grid.shape[k], grid.lo[k], grid.spacing[k]
    s = int(subdivision)
    if emax <= 0:
        return lo, 0.0, n
    w = dx / s
    if wrap:
        return lo, w, n * s
    M = int(np.ceil(emax / w - 1e-6)) + 1
    return lo - M * w, w, s * (n - 1) + 2 * M


def covered_fraction(e: float, width: float) -> float:
    """Length of the node-aligned cells that a box of half-width e around a node touches,
    over the box's own length 2e (>= 1; 1 means the cells tile the box exactly)."""
    if e <= 0:
        return 1.0
    return 2 * np.ceil(e / width - 1e-6) * width / (2 * e)


def auto_subdivision(grid: Grid, ebars: np.ndarray, max_factor: int = 12, max_split: int = 6) -> tuple:
    """Per-axis splits of the grid cells that make the touched cells hug the error boxes.

    The window of whole cells reaches past an error box by up to a cell on each side;
    splitting axis k into s_k pieces shrinks that. Picks, greedily by the largest mean
    gain, s_k in 1..max_split with prod(s_k) <= max_factor (that many more cells to bound).
    """
    ebars = np.atleast_2d(ebars)
    s = [1] * grid.ndim

    def cover(k, sk):
        return float(np.mean([covered_fraction(float(e[k]), grid.spacing[k] / sk) for e in ebars]))

    while True:
        best = None
        for k in range(grid.ndim):
            if not np.any(ebars[:, k] > 0):
                continue
            for sk in range(s[k] + 1, max_split + 1):
                if np.prod(s) // s[k] * sk > max_factor:
                    break
                gain = (cover(k, s[k]) - cover(k, sk)) / (sk / s[k])  # per unit of extra cost
                if gain > 1e-3 and (best is None or gain > best[0]):
                    best = (gain, k, sk)
        if best is None:
            return tuple(s)
        s[best[1]] = best[2]


def _cell_windows(x, c0, width, n_cells, ebar, periodic, axis):
    if width == 0.0:
        return np.arange(len(x)), 1
    r_lo = (x - ebar - c0) / width
    r_hi = (x + ebar - c0) / width
    j_lo = np.floor(r_lo + 1e-6).astype(np.int64)
    j_hi = np.ceil(r_hi - 1e-6).astype(np.int64) - 1
    j_hi = np.maximum(j_hi, j_lo)
    L = int((j_hi - j_lo).max()) + 1
    if periodic:
        if L >= n_cells:
            return np.zeros_like(j_lo), n_cells
    elif j_lo.min() < 0 or j_hi.max() > n_cells - 1:
        raise ValueError(f"axis {axis}: an error box leaves the bounded cells (internal margin error)")
    return j_lo, L


def nn_control_slices(ctrl, grid: Grid, ebars: np.ndarray, u_lo, u_hi, bound: str = "crown",
                      progress: bool = True, parallel_options: dict | None = None, subdivision=1):
    """lo, hi (n_times, *grid.shape, m) for an MLPController over the error boxes ebars (n_times, n).

    ``subdivision``: an int or one int per axis (split the grid cells that many times
    along each axis), or "auto" (``auto_subdivision``).

    The cell bounds are computed by tiles (units of ``rovercore.parallel``; see
    ``_bound_in_chunks`` for ``parallel_options``), the windows after gathering them.
    """

    _engine(bound)  # fail early on an unknown or missing engine
    emax = ebars.max(axis=0)
    if isinstance(subdivision, str):
        if subdivision != "auto":
            raise ValueError(f"cell_subdivision must be an int, one int per axis or 'auto', got {subdivision!r}")
        subdivision = auto_subdivision(grid, ebars)
    sub = tuple(int(v) for v in np.broadcast_to(np.asarray(subdivision), (grid.ndim,)))
    if any(v < 1 for v in sub) or not np.allclose(np.broadcast_to(np.asarray(subdivision), (grid.ndim,)), sub):
        raise ValueError(f"cell_subdivision must be positive integers, got {subdivision!r}")
    # wrap a periodic axis only where the network itself is periodic in that input
    wrap = tuple(grid.is_periodic(k) and k in tuple(getattr(ctrl, "periodic_inputs", ())) for k in range(grid.ndim))
    patterns = {}
    out_lo, out_hi = [], []
    stats = {"cells_bounded": 0, "cell_subdivision": list(sub), "wrapped_axes": [k for k in range(grid.ndim) if wrap[k]]}
    for e in ebars:
        pat = tuple(bool(v > 0) for v in e)
        if pat not in patterns:
            axes = [cell_axis(grid, k, emax[k] if pat[k] else 0.0, sub[k], wrap[k]) for k in range(grid.ndim)]
            lo_edges = [c0 + w * np.arange(nc) if w > 0 else grid.axes[k] for k, (c0, w, nc) in enumerate(axes)]
            mesh = np.meshgrid(*lo_edges, indexing="ij")
            clo = np.stack(mesh, -1).astype(np.float32)
            chi = clo + np.array([w for _, w, _ in axes], np.float32)
            shape = clo.shape[:-1]
            if not any(pat):  # zero error: the network at the nodes, exactly
                y = jnp.asarray(ctrl(jnp.asarray(clo.reshape(-1, grid.ndim))))
                bl = bh = y
            else:
                bl, bh = _bound_in_chunks(bound, ctrl, clo.reshape(-1, grid.ndim),
                                          chi.reshape(-1, grid.ndim), progress, parallel_options=parallel_options)
            patterns[pat] = (axes, bl.reshape(shape + (ctrl.m,)), bh.reshape(shape + (ctrl.m,)))
            stats["cells_bounded"] += int(np.prod(shape)) if any(pat) else 0
        axes, bl, bh = patterns[pat]
        starts, lengths = [], []
        for k, (c0, w, nc) in enumerate(axes):
            st, L = _cell_windows(grid.axes[k], c0, w, nc, float(e[k]), wrap[k], k)
            starts.append(st)
            lengths.append(L)
        periodic = tuple(wrap[k] and axes[k][1] > 0 for k in range(grid.ndim))
        lo, hi = windowed_bounds(bl, bh, starts, tuple(lengths), periodic, u_lo, u_hi)
        out_lo.append(lo)
        out_hi.append(hi)
    return jnp.stack(out_lo), jnp.stack(out_hi), stats


def _engine(name: str):
    engines = {"crown": nn.crown, "crown_ibp": nn.crown_ibp, "ibp": nn.ibp, "auto_lirpa": lirpa.crown_auto_lirpa}
    if name not in engines:
        raise ValueError(f"bound engine must be one of {sorted(engines)}, got {name!r}")
    if name == "auto_lirpa" and not lirpa.available():
        raise ImportError("the bound engine 'auto_lirpa' needs auto_LiRPA and torch installed")
    return engines[name]


def bound_tile(engine: str, ctrl, lo, hi) -> dict:
    """One tile of cells: the network's bounds over boxes lo, hi (N, n) -> (N, m) each."""
    a, b = _engine(engine)(ctrl, jnp.asarray(lo), jnp.asarray(hi))
    return {"lo": np.asarray(a), "hi": np.asarray(b)}


def _bound_in_chunks(engine: str, ctrl, lo, hi, progress, chunk: int = 65536, parallel_options=None):
    """Bounds of many boxes as tiles of ``chunk`` boxes, each a unit of
    ``rovercore.parallel.run_units`` (in-process unless parallel_options say otherwise:
    {"scheduler", "run_dir", "resume", "tile_cells", "min_cluster_units"})."""
    opts = {"scheduler": "inprocess", "run_dir": None, "resume": False, **(parallel_options or {})}
    chunk = int(opts.get("tile_cells", chunk))
    lo, hi = np.asarray(lo, np.float32), np.asarray(hi, np.float32)
    N = lo.shape[0]
    units = [parallel.Unit(f"bounds-{engine}-{i:06d}", {"lo": lo[s:s + chunk], "hi": hi[s:s + chunk]})
             for i, s in enumerate(range(0, N, chunk))]
    # the key guards unit files on resume; without a run directory there is nothing to guard
    tile_key = "" if opts["run_dir"] is None else parallel.job_key(
        [np.asarray(W) for W, _ in ctrl.weights], [np.asarray(b) for _, b in ctrl.weights], ctrl.describe(),
        engine, chunk, lo, hi)
    res = parallel.run_units(bound_tile, units, opts["run_dir"], key=tile_key, shared={"engine": engine, "ctrl": ctrl},
                             scheduler=opts["scheduler"], resume=opts["resume"], progress=progress,
                             desc="NN cell bounds", min_cluster_units=opts.get("min_cluster_units", 64))
    res.raise_failed()
    return (jnp.asarray(np.concatenate([res.results[u.name]["lo"] for u in units])),
            jnp.asarray(np.concatenate([res.results[u.name]["hi"] for u in units])))


def box_control_slices(ctrl, grid: Grid, ebars: np.ndarray, u_lo, u_hi, bound: str = "crown",
                       progress: bool = True, parallel_options: dict | None = None):
    """The paper's way: one bound call per node on its whole error box, per time slice."""

    _engine(bound)
    x = grid.states(np.float32).reshape(-1, grid.ndim)
    los, his = [], []
    for e in ebars:
        a, b = _bound_in_chunks(bound, ctrl, x - e.astype(np.float32), x + e.astype(np.float32), progress,
                                parallel_options=parallel_options)
        los.append(jnp.clip(a, u_lo, u_hi).reshape(grid.shape + (ctrl.m,)))
        his.append(jnp.clip(b, u_lo, u_hi).reshape(grid.shape + (ctrl.m,)))
    return jnp.stack(los), jnp.stack(his)


def network_range_bounds(ctrl, grid: Grid, ebars: np.ndarray, u_lo, u_hi, method: str = "cells",
                         bound: str = "crown", subdivision=1, progress: bool = True,
                         parallel_options: dict | None = None) -> RangeBounds:
    """Sound bounds of a network's clamped output over the boxes ``ebars`` (n_boxes, n) at every
    node of ``grid`` (RangeBounds, ``exact`` False; provenance {"stats": ...}).

    ``method``: "cells" (bound every grid cell once, then window), "box" (one bound call per
    node on its whole error box) or "cells+box" (the intersection of both, each sound);
    ``bound``: the engine ("crown", "crown_ibp", "ibp", "auto_lirpa"); ``subdivision``: the
    cells' split (``nn_control_slices``); ``parallel_options``: where the tiles run.
    """
    if method not in METHODS or bound not in ENGINES:
        raise ValueError(f"method must be 'cells', 'box' or 'cells+box' and bound 'crown', 'crown_ibp', "
                         f"'ibp' or 'auto_lirpa', got {method!r}, {bound!r}")
    if ctrl.n_inputs != grid.ndim:
        raise ValueError(f"the network takes {ctrl.n_inputs} inputs, the grid has {grid.ndim} axes")
    if method in ("cells", "cells+box"):
        lo, hi, stats = nn_control_slices(ctrl, grid, ebars, u_lo, u_hi, bound, progress, parallel_options,
                                          subdivision=subdivision)
        split = stats["cell_subdivision"]
        how = (f"{bound.upper()} bound of every grid cell" + (f" (split {'x'.join(map(str, split))})"
                                                              if any(v > 1 for v in split) else "")
               + ", then window min/max over touched cells")
        if method == "cells+box":
            blo, bhi = box_control_slices(ctrl, grid, ebars, u_lo, u_hi, bound, progress, parallel_options)
            stats = dict(stats, box_tighter_fraction=float(jnp.mean((blo > lo) | (bhi < hi))))
            lo, hi = jnp.maximum(lo, blo), jnp.minimum(hi, bhi)
            how += f", intersected with one {bound.upper()} call per node on the whole error box"
    else:
        lo, hi = box_control_slices(ctrl, grid, ebars, u_lo, u_hi, bound, progress, parallel_options)
        stats, how = {}, f"one {bound.upper()} call per node on the whole error box"
    return RangeBounds(lo, hi, exact=False, method=how + " (conservative)", provenance={"stats": stats})


def _node_cell_windows(x, c0, width, n_cells, e, periodic, axis):
    """Per node, the first and last cell (N,) its own box [x - e, x + e] touches on one axis
    (``_cell_windows`` per node); zero width (the axis has no error): the node itself."""
    if width == 0.0:
        raise AssertionError("handled by the caller")
    j_lo = np.floor((x - e - c0) / width + 1e-6).astype(np.int64)
    j_hi = np.maximum(np.ceil((x + e - c0) / width - 1e-6).astype(np.int64) - 1, j_lo)
    if periodic:
        whole = j_hi - j_lo + 1 >= n_cells
        return np.where(whole, 0, j_lo), np.where(whole, n_cells - 1, j_hi)
    if j_lo.min() < 0 or j_hi.max() > n_cells - 1:
        raise ValueError(f"axis {axis}: an error box leaves the bounded cells (internal margin error)")
    return j_lo, j_hi


def network_node_bounds(ctrl, grid: Grid, boxes, u_lo, u_hi, bound: str = "crown", subdivision=1,
                        progress: bool = True, parallel_options: dict | None = None) -> RangeBounds:
    """The "cells" method with every node's own box: ``boxes`` (n_slices, *grid.shape, n).

    Every grid cell (plus a margin of the largest box) is bounded once by the engine, as
    ``nn_control_slices`` does; each node then takes the min/max over the cells its own box
    touches (variable windows: ``window.variable_window_extremes``). An axis with no error
    anywhere has the nodes as its cells; a node with no error on an axis that has some
    elsewhere takes the one cell above it (sound: it holds the node). ``subdivision`` "auto"
    is chosen for the largest box. RangeBounds (``exact`` False; provenance {"stats": ...})."""
    _engine(bound)
    boxes = np.asarray(boxes, float)
    n = grid.ndim
    N = int(np.prod(grid.shape))
    emax = boxes.reshape(-1, n).max(0)
    if isinstance(subdivision, str):
        if subdivision != "auto":
            raise ValueError(f"cell_subdivision must be an int, one int per axis or 'auto', got {subdivision!r}")
        subdivision = auto_subdivision(grid, emax[None])
    sub = tuple(int(v) for v in np.broadcast_to(np.asarray(subdivision), (n,)))
    if any(v < 1 for v in sub) or not np.allclose(np.broadcast_to(np.asarray(subdivision), (n,)), sub):
        raise ValueError(f"cell_subdivision must be positive integers, got {subdivision!r}")
    wrap = tuple(grid.is_periodic(k) and k in tuple(getattr(ctrl, "periodic_inputs", ())) for k in range(n))
    axes = [cell_axis(grid, k, float(emax[k]), sub[k], wrap[k]) for k in range(n)]
    lo_edges = [c0 + w * np.arange(nc) if w > 0 else grid.axes[k] for k, (c0, w, nc) in enumerate(axes)]
    clo = np.stack(np.meshgrid(*lo_edges, indexing="ij"), -1).astype(np.float32)
    chi = clo + np.array([w for _, w, _ in axes], np.float32)
    cshape = clo.shape[:-1]
    if not np.any(emax > 0):  # no error anywhere: the network at the nodes, exactly
        bl = bh = jnp.asarray(ctrl(jnp.asarray(clo.reshape(-1, n))))
    else:
        bl, bh = _bound_in_chunks(bound, ctrl, clo.reshape(-1, n), chi.reshape(-1, n), progress,
                                  parallel_options=parallel_options)
    bl, bh = bl.reshape(cshape + (ctrl.m,)), bh.reshape(cshape + (ctrl.m,))
    states = grid.states(np.float64).reshape(-1, n)
    node_idx = np.unravel_index(np.arange(N), grid.shape)
    periodic = tuple(wrap[k] and axes[k][1] > 0 for k in range(n))
    los, his = [], []
    for b in boxes:
        e = b.reshape(N, n)
        firsts, lasts = [], []
        for k, (c0, w, nc) in enumerate(axes):
            if w == 0.0:
                firsts.append(node_idx[k])
                lasts.append(node_idx[k])
            else:
                f, l1 = _node_cell_windows(states[:, k], c0, w, nc, e[:, k], periodic[k], k)
                firsts.append(f)
                lasts.append(l1)
        lo, hi = variable_window_extremes(bl, bh, firsts, lasts, periodic)
        los.append(np.clip(lo, np.asarray(u_lo), np.asarray(u_hi)).reshape(grid.shape + (ctrl.m,)))
        his.append(np.clip(hi, np.asarray(u_lo), np.asarray(u_hi)).reshape(grid.shape + (ctrl.m,)))
    split = "x".join(map(str, sub))
    how = (f"{bound.upper()} bound of every grid cell" + (f" (split {split})" if any(v > 1 for v in sub) else "")
           + ", then min/max over the cells each node's own box touches (conservative)")
    stats = {"cells_bounded": int(np.prod(cshape)) if np.any(emax > 0) else 0, "cell_subdivision": list(sub),
             "wrapped_axes": [k for k in range(n) if wrap[k]]}
    return RangeBounds(jnp.asarray(np.stack(los)), jnp.asarray(np.stack(his)), exact=False, method=how,
                       provenance={"stats": stats})
