"""ControlSet: boxes U(x, t) = [lo, hi] ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid.

Shapes: ``lo``, ``hi`` are (n_times, *grid.shape, m) at the forward sample times
``times`` (s, from 0 at the start of the horizon). Between two samples the set is
the union of the two adjacent slices, which is sound when ebar(t) between the
samples is no larger than the larger of the two endpoint boxes (true for constant
and growing bounds; checked at build time on midpoints).

``exact`` is True when each box is exactly the range of the (clamped) controller
over the error box and the control is scalar (then the Hamiltonian's minimum over
U is the true minimum over errors); otherwise the set is a sound over-approximation
("conservative").
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import as_error, error_bound
from ..grid import Grid
from .window import axis_windows, window_extreme_1d

__all__ = ["ControlSet", "control_set", "corner_range", "box_min", "to_arrays", "from_arrays"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ControlSet:
    """Control boxes on a grid at forward times.

    Attributes:
        lo, hi: (n_times, *grid.shape, m) bounds (control units).
        times: (n_times,) forward sample times (s).
        exact: True for an exact range with a scalar control (see module docstring).
        method: how it was computed ("corners", ...).
        provenance: optional pytree telling which estimate produced each extreme.
    """

    lo: Any
    hi: Any
    times: Any
    exact: bool = field(default=False, metadata=dict(static=True))
    method: str = field(default="", metadata=dict(static=True))
    provenance: Any = None

    @property
    def m(self) -> int:
        return self.lo.shape[-1]

    def at(self, t):
        """(lo, hi) of shape (*grid.shape, m) at forward time t (traceable): the union of
        the two slices around t (a single slice when there is one)."""
        if self.lo.shape[0] == 1:
            return self.lo[0], self.hi[0]
        k = self.pair_index(t)
        lo = jnp.minimum(self.lo[k], self.lo[k + 1])
        hi = jnp.maximum(self.hi[k], self.hi[k + 1])
        return lo, hi

    def pair_index(self, t):
        """k with slices k and k + 1 the pair around forward time(s) t (traceable; needs two
        or more slices)."""
        return pair_index(self.times, t)

    def support(self, c, t=0.0):
        """min over u in U(x, t) of c . u at every node; c (*grid.shape, m)."""
        lo, hi = self.at(t)
        return jnp.sum(box_min(jnp.asarray(c), lo, hi), axis=-1)

    def corners(self, t=0.0):
        """The 2^m corner controls of every box, shape (2^m, *grid.shape, m)."""
        lo, hi = self.at(t)
        m = lo.shape[-1]
        picks = np.array(list(itertools.product((0, 1), repeat=m)), dtype=bool)
        return jnp.stack([jnp.where(jnp.asarray(p), hi, lo) for p in picks])

    def describe(self) -> dict:
        return {"method": self.method, "exact": self.exact, "n_times": int(self.lo.shape[0]),
                "times": np.asarray(self.times).tolist() if self.lo.shape[0] <= 200 else "many",
                "m": self.m}


def pair_index(times, t):
    """k with ``times[k]`` and ``times[k + 1]`` the pair of slice times around forward time(s)
    t, clipped to the first and last pair (traceable; needs two or more times)."""
    return jnp.clip(jnp.searchsorted(times, t, side="right") - 1, 0, times.shape[0] - 2)


def to_arrays(cs: ControlSet) -> dict:
    """A network's ControlSet as plain arrays (lo, hi, times, and meta as JSON text) for npz
    caches; ``from_arrays`` rebuilds it. Only JSON provenance travels (a network's bound
    statistics); a table's is rebuilt from its controller, so tables are refused here."""
    import json

    prov = cs.provenance
    if prov is not None and not isinstance(prov, dict):
        raise TypeError(f"only JSON provenance can be stored, not {type(prov).__name__}; "
                        "recompute table control sets (they are cheap) instead of storing them")
    meta = {"exact": bool(cs.exact), "method": cs.method, "provenance": prov}
    return {"lo": np.asarray(cs.lo), "hi": np.asarray(cs.hi), "times": np.asarray(cs.times),
            "meta": np.asarray(json.dumps(meta, default=lambda o: o.item() if hasattr(o, "item") else str(o)))}


def from_arrays(arrays) -> ControlSet:
    """The ControlSet of ``to_arrays`` (checked: shapes and finite, lo <= hi)."""
    import json

    lo, hi, times = (np.asarray(arrays[k]) for k in ("lo", "hi", "times"))
    meta = json.loads(str(np.asarray(arrays["meta"])))
    if lo.shape != hi.shape or lo.ndim < 2 or lo.shape[0] != times.shape[0]:
        raise ValueError(f"stored control set has inconsistent shapes lo {lo.shape}, hi {hi.shape}, "
                         f"times {times.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise ValueError("stored control set has non-finite bounds or lo > hi; delete the file and recompute")
    return ControlSet(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(times), exact=bool(meta["exact"]),
                      method=meta["method"], provenance=meta["provenance"])


def box_min(c, lo, hi):
    """min over u in [lo, hi] of c * u, elementwise (the support function of a box)."""
    return jnp.minimum(c * lo, c * hi)


def corner_range(fn, x, ebar, u_lo, u_hi):
    """Exact range of a componentwise-monotone law over x + [-ebar, ebar] at every node.

    Args:
        fn: one-estimate law (n,) -> (m,).
        x: tuple of n node-coordinate arrays (*shape).
        ebar: (n,) half-widths (may be traced).
        u_lo, u_hi: (m,) actuator limits; the law is clamped to them (clamping is
            monotone, so the clamped range is the clamp of the range).

    Returns:
        lo, hi of shape (*shape, m), and the corner index (int) attaining each.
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


def interval_range(fn, grid: Grid, ebar, u_lo, u_hi):
    """Sound bounds (*grid.shape, m) of a law over x +- ebar at every node (interval arithmetic)."""
    from .interval import interval_bounds

    states = jnp.asarray(grid.states(np.float32)).reshape(-1, grid.ndim)
    e = jnp.asarray(ebar, jnp.float32)
    lo, hi = jax.jit(jax.vmap(lambda x: interval_bounds(lambda s: jnp.atleast_1d(fn(s)), x - e, x + e)))(states)
    m = lo.shape[-1]
    lo = jnp.clip(lo, u_lo, u_hi).reshape(grid.shape + (m,))
    hi = jnp.clip(hi, u_lo, u_hi).reshape(grid.shape + (m,))
    return lo, hi


def _check_between_samples(error, times, n) -> None:
    """Soundness of the union rule: ebar at midpoints must not exceed the larger endpoint."""
    for t0, t1 in zip(times[:-1], times[1:]):
        b0, b1 = error_bound(error, t0, n), error_bound(error, t1, n)
        for s in (0.25, 0.5, 0.75):
            bm = error_bound(error, t0 + s * (t1 - t0), n)
            if np.any(bm > np.maximum(b0, b1) + 1e-9):
                raise ValueError(
                    f"the error bound is larger between the samples {t0} and {t1} s than at both ends "
                    f"({bm.tolist()} vs {b0.tolist()}, {b1.tolist()}): the control set would be unsound "
                    "there; pass finer control-set times")


def control_set(controller, error, grid: Grid, times=None, *, dynamics=None, nn_method: str = "cells",
                nn_bound: str = "crown", progress: bool = True, parallel: dict | None = None,
                cell_subdivision=1, table_bound: str = "touched") -> ControlSet:
    """Compute U(x, t) for a controller and an error bound on a grid.

    Args:
        controller: an AnalyticController (monotone=True uses exact corners).
        error: a BoxError, GrowingBoxError or callable bound(t) -> (n,).
        grid: the state grid.
        times: forward sample times (s); default (0,) for a constant box.
        dynamics: optional ControlAffineDynamics whose control limits clamp the law.
        nn_method: for networks, "cells" (bound every grid cell once, then window; default)
            or "box" (one bound call per node on its whole error box, the paper's way), or
            "cells+box" (the intersection of both: each is sound, so their intersection is,
            and it is the tighter of the two wherever the cells are coarse next to the box;
            costs one extra bound call per node and time slice).
        nn_bound: "crown" (default), "crown_ibp", "ibp", or "auto_lirpa" (optional backend, if
            installed).
        table_bound: for tables, "touched" (default: min/max over the nodes of every cell the
            box touches, which reaches up to one cell past the box) or "exact" (the range of
            the interpolant over the box itself, ``bounds.table``). Both are sound for the
            interpolant; "exact" is tighter, but then nothing absorbs the grid's resolution
            where the control switches inside a cell (the rover's 100^3 grid: the exact set's
            BRT is 17 % smaller at T = 5 s and misses a few falsified states, the touched
            set's misses none), so the touched set stays the default.
        cell_subdivision: networks, "cells": split each grid cell this many times per axis
            (an int, one int per axis, or "auto") so the touched cells reach less past
            the error box; costs that factor more cell bounds (the window is unchanged).
        parallel: where the network's bound tiles run, {"scheduler": "inprocess" (default),
            "auto", "local" or an address, "run_dir": folder for tile files, "resume": bool}
            (``rovercore.parallel``); the window min/max runs here after gathering.

    Returns:
        ControlSet with lo, hi (n_times, *grid.shape, m).
    """
    from ..controllers.analytic import AnalyticController

    err = as_error(error)
    if times is None:
        if not err.time_invariant:
            raise ValueError("a time-varying error bound needs control-set times (forward, in s)")
        times = np.zeros(1)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    if times.ndim != 1 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError(f"control-set times must be finite and strictly increasing, got {times.tolist()}")
    if len(times) > 1:
        _check_between_samples(err, times, grid.ndim)
    ebars = np.stack([error_bound(err, t, grid.ndim) for t in times])
    u_lo, u_hi = _limits(dynamics, controller, grid)
    if isinstance(controller, AnalyticController) and not controller.monotone:
        slices = [interval_range(controller.one, grid, e, u_lo, u_hi) for e in ebars]
        return ControlSet(jnp.stack([s[0] for s in slices]), jnp.stack([s[1] for s in slices]),
                          jnp.asarray(times, jnp.float32), exact=False,
                          method="interval inclusion of the law over the error box (conservative)")
    if isinstance(controller, AnalyticController):
        x = grid.coordinates(jnp.float32)
        outs = [corner_range(controller.one, x, jnp.asarray(e, jnp.float32), u_lo, u_hi) for e in ebars]
        lo = jnp.stack([o[0] for o in outs])
        hi = jnp.stack([o[1] for o in outs])
        prov = {"corner_lo": jnp.stack([o[2] for o in outs]), "corner_hi": jnp.stack([o[3] for o in outs]),
                "ebar": jnp.asarray(ebars, jnp.float32)}
        return ControlSet(lo, hi, jnp.asarray(times, jnp.float32), exact=lo.shape[-1] == 1,
                          method="corners (monotone law)", provenance=prov)
    from ..controllers.mlp import MLPController
    from ..controllers.tabulated import TabulatedController

    if isinstance(controller, MLPController):
        from .nn_control_set import box_control_slices, nn_control_slices

        if nn_method not in ("cells", "box", "cells+box") or nn_bound not in ("crown", "crown_ibp", "ibp",
                                                                                "auto_lirpa"):
            raise ValueError(f"nn_method must be 'cells', 'box' or 'cells+box' and nn_bound 'crown', 'crown_ibp', "
                             f"'ibp' or 'auto_lirpa', "
                             f"got {nn_method!r}, {nn_bound!r}")
        if controller.n_inputs != grid.ndim:
            raise ValueError(f"the network takes {controller.n_inputs} inputs, the grid has {grid.ndim} axes")
        if nn_method in ("cells", "cells+box"):
            lo, hi, stats = nn_control_slices(controller, grid, ebars, u_lo, u_hi, nn_bound, progress, parallel,
                                              subdivision=cell_subdivision)
            split = stats["cell_subdivision"]
            how = (f"{nn_bound.upper()} bound of every grid cell" + (f" (split {'x'.join(map(str, split))})"
                                                                    if any(v > 1 for v in split) else "")
                   + ", then window min/max over touched cells")
            if nn_method == "cells+box":
                blo, bhi = box_control_slices(controller, grid, ebars, u_lo, u_hi, nn_bound, progress, parallel)
                stats = dict(stats, box_tighter_fraction=float(jnp.mean((blo > lo) | (bhi < hi))))
                lo, hi = jnp.maximum(lo, blo), jnp.minimum(hi, bhi)
                how += f", intersected with one {nn_bound.upper()} call per node on the whole error box"
        else:
            lo, hi = box_control_slices(controller, grid, ebars, u_lo, u_hi, nn_bound, progress, parallel)
            stats, how = {}, f"one {nn_bound.upper()} call per node on the whole error box"
        return ControlSet(lo, hi, jnp.asarray(times, jnp.float32), exact=False,
                          method=how + " (conservative)", provenance={"stats": stats})
    if table_bound not in ("touched", "exact"):
        raise ValueError(f"table_bound must be 'touched' or 'exact', got {table_bound!r}")
    if isinstance(controller, TabulatedController) and table_bound == "exact":
        from . import table as tb

        from tqdm.auto import tqdm

        widths = tb.plan_widths(controller.grid, grid, ebars)  # one compiled program for all slices
        cache = {}
        los, his = [], []
        for e in tqdm(ebars, desc="exact table range (time slices)", delay=2.0, leave=False, disable=not progress):
            k = np.asarray(e, np.float64).tobytes()
            if k not in cache:
                cache[k] = tb.interpolant_range(controller, grid, e, u_lo, u_hi, widths)
            los.append(cache[k][0])
            his.append(cache[k][1])
        return ControlSet(jnp.stack(los), jnp.stack(his), jnp.asarray(times, jnp.float32), exact=controller.m == 1,
                          method="table: exact range of the interpolant over the box",
                          provenance=TableProvenance(controller, grid, np.asarray(ebars, float), exact=True))
    if isinstance(controller, TabulatedController):
        cache = {}  # slices with the same windows share one computation
        los, his = [], []
        for e in ebars:
            starts, lengths = table_windows(controller.grid, grid, e)
            key = (tuple(s.tobytes() for s in starts), lengths)
            if key not in cache:
                cache[key] = table_range(controller, starts, lengths, u_lo, u_hi)
            los.append(cache[key][0])
            his.append(cache[key][1])
        return ControlSet(jnp.stack(los), jnp.stack(his), jnp.asarray(times, jnp.float32), exact=False,
                          method="table: min/max over the nodes of the touched cells (sound for the interpolant)",
                          provenance=TableProvenance(controller, grid, np.asarray(ebars, float)))
    raise TypeError(f"no control-set method for {type(controller).__name__}")


def table_windows(tg: Grid, grid: Grid, ebar):
    """Per-axis window starts (table indices) and lengths for the boxes around ``grid``'s nodes."""
    if tg.ndim != grid.ndim:
        raise ValueError(f"the table has {tg.ndim} axes, the verification grid {grid.ndim}")
    starts, lengths = [], []
    for k in range(grid.ndim):
        if grid.is_periodic(k) != tg.is_periodic(k):
            raise ValueError(f"axis {k} is periodic on one grid and not on the other")
        if tg.is_periodic(k) and not np.isclose(tg.hi[k] - tg.lo[k], grid.hi[k] - grid.lo[k]):
            raise ValueError(f"axis {k}: periodic axes of the table and the grid need the same period")
        st, L = axis_windows(grid.axes[k], tg.lo[k], tg.spacing[k], tg.shape[k], float(ebar[k]),
                             tg.is_periodic(k), k)
        if tg.is_periodic(k) and L >= tg.shape[k]:
            st, L = np.zeros_like(st), tg.shape[k]  # a window as wide as the period sees every node
        starts.append(st)
        lengths.append(int(L))
    return starts, tuple(lengths)


def table_range(controller, starts, lengths, u_lo, u_hi):
    """Bounds (*grid.shape, m) of a table's interpolant over the error boxes given by windows,
    clamped to [u_lo, u_hi]."""
    tg = controller.grid
    return windowed_bounds(controller.table, controller.table, starts, lengths,
                           tuple(tg.is_periodic(k) for k in range(tg.ndim)), u_lo, u_hi)


def windowed_bounds(lo_table, hi_table, starts, lengths, periodic, u_lo, u_hi):
    """min of lo_table and max of hi_table over per-axis windows, clamped to [u_lo, u_hi]."""
    spans = tuple(int(st.max() - st.min() + L) for st, L in zip(starts, lengths))
    lo, hi = _extremes(lo_table, hi_table, tuple(jnp.asarray(s, jnp.int32) for s in starts),
                       tuple(int(s.min()) for s in starts), tuple(lengths), spans, tuple(periodic))
    return jnp.clip(lo, u_lo, u_hi), jnp.clip(hi, u_lo, u_hi)


@functools.partial(jax.jit, static_argnames=("first", "lengths", "spans", "periodic"))
def _extremes(lo_table, hi_table, starts, first, lengths, spans, periodic):
    """min of ``lo_table`` and max of ``hi_table`` (*T, m) over per-axis windows, one
    separable pass per axis.

    starts[k]: (n_query_k,) first table index of each window on axis k (the smallest is
    ``first[k]``); lengths[k]: the window length; spans[k]: table nodes needed on axis k.
    Periodic axes wrap by indexing modulo the table size.
    """
    T = lo_table.shape[:-1]
    out = []
    for kind, table in (("min", lo_table), ("max", hi_table)):
        v = table
        for axis in range(len(T)):
            need = first[axis] + jnp.arange(spans[axis])
            if periodic[axis]:
                need = jnp.mod(need, T[axis])
            v = window_extreme_1d(jnp.take(v, need, axis=axis), lengths[axis], axis, kind)
            v = jnp.take(v, starts[axis] - first[axis], axis=axis)
        out.append(v)
    return out[0], out[1]


@dataclass(frozen=True)
class TableProvenance:
    """Which table node (which estimate x_hat) attains each extreme, found on demand.

    The windows are recomputed for one node and searched exactly, so storing a full
    argmin array for every slice is not needed.
    """

    controller: Any
    grid: Grid
    ebars: np.ndarray  # (n_times, n)
    exact: bool = False  # the extremes of the interpolant over the box, not the touched nodes

    def estimate(self, node, slice_index: int, component: int = 0, which: str = "lo") -> np.ndarray:
        """The estimate x_hat (n,) holding the min ("lo") or max ("hi") for a grid node index:
        a table node of a touched cell, or with ``exact`` the extreme point in the box."""
        x = np.array([self.grid.axes[k][i] for k, i in enumerate(node)])
        if self.exact:
            from .table import box_widths, interpolant_extreme_estimate

            # the largest slice's box sizes the search: one compiled program for every call
            widths = box_widths(self.controller.grid, np.asarray(self.ebars).max(0))
            return interpolant_extreme_estimate(self.controller, x, self.ebars[slice_index], component, which,
                                                widths)
        return table_extreme_estimate(self.controller, x, self.ebars[slice_index], component, which)


def table_extreme_estimate(controller, x, ebar, component: int = 0, which: str = "lo") -> np.ndarray:
    """The table node x_hat (n,) of a touched cell of x +- ebar holding the min or max of the table."""
    tg = controller.grid
    idx = []
    for k in range(tg.ndim):
        st, L = axis_windows(np.asarray(x[k:k + 1], float), tg.lo[k], tg.spacing[k], tg.shape[k],
                             float(ebar[k]), tg.is_periodic(k), k)
        js = st[0] + np.arange(min(L, tg.shape[k]) if tg.is_periodic(k) else L)
        idx.append(np.mod(js, tg.shape[k]) if tg.is_periodic(k) else js)
    block = np.asarray(controller.table)[np.ix_(*idx)][..., component]
    flat = int(block.argmin() if which == "lo" else block.argmax())
    local = np.unravel_index(flat, block.shape)
    return np.array([tg.axes[k][idx[k][local[k]]] for k in range(len(idx))])


def _limits(dynamics, controller, grid):
    """Actuator limits (m,) that clamp the controller (infinite without dynamics)."""
    if dynamics is not None:
        return jnp.asarray(dynamics.u_lo, jnp.float32), jnp.asarray(dynamics.u_hi, jnp.float32)
    m = getattr(controller, "m", None)
    if m is None:
        m = int(np.asarray(controller(jnp.zeros((1, grid.ndim), jnp.float32))).shape[-1])
    return jnp.full((m,), -jnp.inf), jnp.full((m,), jnp.inf)
