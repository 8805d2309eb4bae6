"""ControlSet: boxes U(x, t) = [lo, hi] ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid.

Shapes: ``lo``, ``hi`` are (n_times, *grid.shape, m) at the forward sample times
``times`` (s, from 0 at the start of the horizon). With two or more times, slice k
(k < n_times - 1) stands for the whole interval [t_k, t_{k+1}]: it is computed on the
box ``errors.error_sup(error, t_k, t_{k+1})`` (the sup of ebar over the interval: exact
for constant and growing bounds, an interval inclusion for a callable), so it contains
the controller's range at every instant of the interval; ``at(t)`` returns that slice
alone. The last slice repeats the last interval's (it is read at t = t_N only). One time:
the set at that instant (a constant bound: at every instant).

``exact`` is True only when each box is exactly the range of the (clamped) controller
over the error box, the control is scalar (then the Hamiltonian's minimum over U is the
true minimum over errors) and the bound is time-invariant (under a time-varying bound a
slice covers a whole interval's largest box: conservative). Otherwise the set is a sound
over-approximation ("conservative"). ``built_for`` (JSON) records what the set was
computed for (the error bound's boxes, the grid, the controller's fingerprint, the
control limits); ``verify(control_set=...)`` refuses a set built for something else.
"""

from __future__ import annotations

import functools
import itertools
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..perception import as_error, describe_error, error_bound, error_sup
from ..grid import Grid
from .window import axis_windows, window_extreme_1d

__all__ = ["ControlSet", "control_set", "corner_range", "box_min", "to_arrays", "from_arrays", "slice_boxes",
           "controller_fingerprint", "check_provenance", "refute_monotone", "StaleControlSet", "FORMAT"]

# stored sets carry this marker: slice k stands for [t_k, t_{k+1}] (computed on the sup box).
# Files without it were written under the old reading (the union of two neighbouring
# slices, computed on the end boxes) and are refused.
FORMAT = "rovercore.ControlSet/intervals-1"


class StaleControlSet(ValueError):
    """A stored control set of another (older) format: recompute it."""


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class ControlSet:
    """Control boxes on a grid at forward times.

    Attributes:
        lo, hi: (n_times, *grid.shape, m) bounds (control units).
        times: (n_times,) forward sample times (s).
        exact: True for an exact range with a scalar control under a time-invariant
            bound (see module docstring).
        method: how it was computed ("corners", ...).
        provenance: optional pytree telling which estimate produced each extreme.
        built_for: JSON text of what the set was computed for (``check_provenance``);
            empty for a hand-made set.
    """

    lo: Any
    hi: Any
    times: Any
    exact: bool = field(default=False, metadata=dict(static=True))
    method: str = field(default="", metadata=dict(static=True))
    provenance: Any = None
    built_for: str = field(default="", metadata=dict(static=True))

    @property
    def m(self) -> int:
        return self.lo.shape[-1]

    def at(self, t):
        """(lo, hi) of shape (*grid.shape, m) at forward time t (traceable): slice k of the
        interval [t_k, t_{k+1}] holding t (a single slice when there is one)."""
        if self.lo.shape[0] == 1:
            return self.lo[0], self.hi[0]
        k = self.pair_index(t)
        return self.lo[k], self.hi[k]

    def pair_index(self, t):
        """k with [times[k], times[k + 1]] the interval holding forward time(s) t, i.e. the
        slice ``at(t)`` reads (traceable; needs two or more slices)."""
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
        import json

        built = json.loads(self.built_for) if self.built_for else None
        return {"method": self.method, "exact": self.exact, "n_times": int(self.lo.shape[0]),
                "times": np.asarray(self.times).tolist() if self.lo.shape[0] <= 200 else "many",
                "m": self.m, "built_for": None if built is None else
                {k: built[k] for k in ("error", "grid", "controller", "u_lo", "u_hi") if k in built}}


def pair_index(times, t):
    """k with [``times[k]``, ``times[k + 1]``] the interval holding forward time(s) t, clipped
    to the first and last interval (traceable; needs two or more times). Slice k of a
    ControlSet covers that whole interval."""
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
    meta = {"format": FORMAT, "exact": bool(cs.exact), "method": cs.method, "provenance": prov,
            "built_for": cs.built_for}
    return {"lo": np.asarray(cs.lo), "hi": np.asarray(cs.hi), "times": np.asarray(cs.times),
            "meta": np.asarray(json.dumps(meta, default=lambda o: o.item() if hasattr(o, "item") else str(o)))}


def from_arrays(arrays) -> ControlSet:
    """The ControlSet of ``to_arrays`` (checked: shapes and finite, lo <= hi)."""
    import json

    lo, hi, times = (np.asarray(arrays[k]) for k in ("lo", "hi", "times"))
    meta = json.loads(str(np.asarray(arrays["meta"])))
    if meta.get("format") != FORMAT:
        raise StaleControlSet(
            f"stored control set has format {meta.get('format')!r}, not {FORMAT!r}: it was written when a "
            "slice was read as the union of two neighbouring slices computed on the end boxes, which misses "
            "error bounds larger between samples; delete the file and recompute")
    if lo.shape != hi.shape or lo.ndim < 2 or lo.shape[0] != times.shape[0]:
        raise ValueError(f"stored control set has inconsistent shapes lo {lo.shape}, hi {hi.shape}, "
                         f"times {times.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi)) and np.all(lo <= hi)):
        raise ValueError("stored control set has non-finite bounds or lo > hi; delete the file and recompute")
    return ControlSet(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(times), exact=bool(meta["exact"]),
                      method=meta["method"], provenance=meta["provenance"], built_for=meta.get("built_for", ""))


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


def slice_boxes(error, times, n: int) -> np.ndarray:
    """The error boxes (n_times, n) the slices are computed on: slice k < n_times - 1 on the
    sup of ebar over [t_k, t_{k+1}] (``errors.error_sup``), the last slice on the last
    interval's box again; one time: ebar at that instant."""
    times = np.asarray(times, float)
    if len(times) == 1:
        return error_bound(error, float(times[0]), n)[None]
    boxes = [error_sup(error, float(a), float(b), n) for a, b in zip(times[:-1], times[1:])]
    return np.stack(boxes + [boxes[-1]])


def _digest(*arrays) -> str:
    import hashlib

    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _code_digest(code) -> str:
    """Byte code, names and constants of a code object, nested code objects by their own
    digest (their repr holds a memory address)."""
    import hashlib
    import types

    consts = [_code_digest(c) if isinstance(c, types.CodeType) else repr(c) for c in code.co_consts]
    text = "|".join([code.co_code.hex(), repr(code.co_names), *consts])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _function_digest(fn) -> str:
    """Module, qualified name, byte code and simple closure values of a Python function."""
    import hashlib

    code = getattr(fn, "__code__", None)
    parts = [getattr(fn, "__module__", ""), getattr(fn, "__qualname__", repr(type(fn)))]
    if code is not None:
        parts += [_code_digest(code)]
    for cell in getattr(fn, "__closure__", None) or ():
        try:
            v = cell.cell_contents
        except ValueError:
            continue
        if isinstance(v, (int, float, complex, str, bool)):
            parts.append(repr(v))
        elif hasattr(v, "shape"):
            try:
                parts.append(_digest(v))
            except (TypeError, ValueError):
                parts.append(type(v).__name__)
        elif callable(v):
            parts.append(_function_digest(v))
        else:
            parts.append(type(v).__name__)
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


def controller_fingerprint(controller) -> dict:
    """What identifies a control law (not its monotonicity declaration): a table's or a
    network's numbers by digest, an analytic law's function (module, qualified name, byte
    code, simple closure values) and its parameters by digest."""
    from ..controllers.analytic import AnalyticController
    from ..controllers.mlp import MLPController
    from ..controllers.tabulated import TabulatedController

    if isinstance(controller, AnalyticController):
        leaves = jax.tree_util.tree_leaves(controller.params)
        return {"type": "AnalyticController", "fn": getattr(controller.fn, "__qualname__", repr(controller.fn)),
                "fn_digest": _function_digest(controller.fn), "params_digest": _digest(*leaves)}
    if isinstance(controller, TabulatedController):
        return {"type": "TabulatedController", "grid": controller.grid.describe(),
                "table_digest": _digest(controller.table)}
    if isinstance(controller, MLPController):
        arrays = [a for W, b in controller.weights for a in (W, b)]
        return {"type": "MLPController", "describe": controller.describe(), "weights_digest": _digest(*arrays),
                "scaling_digest": _digest(controller.in_min, controller.in_max)}
    desc = getattr(controller, "describe", None)
    return {"type": type(controller).__name__, "describe": desc() if callable(desc) else repr(controller)}


def _built_for(err, times, boxes, grid: Grid, controller, u_lo, u_hi) -> str:
    import json

    rec = {"error": describe_error(err), "time_invariant_error": bool(err.time_invariant),
           "times": np.asarray(times, float).tolist(), "boxes": np.asarray(boxes, float).tolist(),
           "grid": {"lo": list(map(float, grid.lo)), "hi": list(map(float, grid.hi)), "shape": list(grid.shape),
                    "periodic_dims": list(grid.periodic_dims)},
           "controller": controller_fingerprint(controller),
           "u_lo": np.asarray(u_lo, float).tolist(), "u_hi": np.asarray(u_hi, float).tolist()}
    return json.dumps(rec, sort_keys=True, default=str)


def check_provenance(cs: ControlSet, error, grid: Grid, controller, dynamics, horizon: float) -> None:
    """Refuse a given ControlSet built for another error bound, grid, controller or control
    limits, or one whose times do not start at 0 and reach the horizon (ValueError naming
    the field). A hand-made set (empty ``built_for``) is accepted only with controller None
    (the set is then the model), with a warning."""
    import json
    import warnings

    err = as_error(error)
    times = np.asarray(cs.times, float)
    n = grid.ndim
    if np.asarray(cs.lo).shape[1:-1] != tuple(grid.shape):
        raise ValueError(f"control_set: its boxes have grid shape {np.asarray(cs.lo).shape[1:-1]}, the grid "
                         f"{tuple(grid.shape)}")
    if len(times) > 1:
        if abs(times[0]) > 1e-6 or times[-1] < horizon - 1e-6:
            raise ValueError(f"control_set times: they span [{times[0]}, {times[-1]}] s; a control set must cover "
                             f"the forward times [0, horizon] = [0, {horizon}] s (start at 0, reach the horizon)")
    elif not err.time_invariant:
        raise ValueError("control_set times: a single-slice set holds for one instant, but the error bound is "
                         "time-varying; compute it with times from 0 to the horizon")
    if not cs.built_for:
        if controller is not None:
            raise ValueError("control_set: this set records no provenance (built_for is empty: a hand-made set), so "
                             "it cannot be checked against the controller, error bound and grid; compute it with "
                             "control_set(), or pass controller=None to use it as the model itself")
        warnings.warn("verify(): the given control set records no provenance; it is used as the model as it is "
                      "(nothing checks it against an error bound or a grid)", UserWarning, stacklevel=3)
        return
    rec = json.loads(cs.built_for)
    if not np.allclose(times, rec["times"], rtol=0, atol=1e-6):
        raise ValueError("control_set times: the set's times differ from those it was computed for")
    want = describe_error(err)
    if rec["error"].get("type") != want.get("type"):
        raise ValueError(f"control_set error: built for a {rec['error'].get('type')} bound, verifying with a "
                         f"{want.get('type')} bound")
    boxes = slice_boxes(err, times, n)
    got = np.asarray(rec["boxes"], float)
    if got.shape != boxes.shape or not np.allclose(got, boxes, rtol=1e-6, atol=1e-7):
        raise ValueError(f"control_set error: built for the error boxes {got.tolist()[:3]}..., the given bound gives "
                         f"{boxes.tolist()[:3]}... at its times ({rec['error']} vs {want})")
    g = rec["grid"]
    for name, mine, theirs in (("lo", grid.lo, g["lo"]), ("hi", grid.hi, g["hi"])):
        if not np.allclose(np.asarray(mine, float), np.asarray(theirs, float), rtol=0, atol=1e-9):
            raise ValueError(f"control_set grid {name}: built for {theirs}, verifying on {list(mine)}")
    if list(grid.shape) != list(g["shape"]):
        raise ValueError(f"control_set grid shape: built for {g['shape']}, verifying on {list(grid.shape)}")
    if list(grid.periodic_dims) != list(g["periodic_dims"]):
        raise ValueError(f"control_set grid periodic_dims: built for {g['periodic_dims']}, verifying on "
                         f"{list(grid.periodic_dims)}")
    mine = None if controller is None else json.loads(json.dumps(controller_fingerprint(controller), sort_keys=True,
                                                                  default=str))
    if controller is not None and mine != rec["controller"]:
        raise ValueError(f"control_set controller: built for {rec['controller']}, verifying {mine}")
    if dynamics is not None:
        for name, mine, theirs in (("u_lo", dynamics.u_lo, rec["u_lo"]), ("u_hi", dynamics.u_hi, rec["u_hi"])):
            theirs = np.asarray(theirs, float)
            if np.all(np.isinf(theirs)):
                continue  # computed unclamped: a superset of the clamped range
            if theirs.shape != np.shape(mine) or not np.allclose(theirs, np.asarray(mine, float), atol=1e-7):
                raise ValueError(f"control_set control limits {name}: built for {theirs.tolist()}, the dynamics have "
                                 f"{np.asarray(mine).tolist()}")


def refute_monotone(controller, grid: Grid, ebars, u_lo, u_hi, *, max_nodes: int = 2048, samples: int = 8,
                    seed: int = 0):
    """Search for a sample of the clamped law outside its corner range over an error box.

    Checks the boxes x +- ebar (ebars (K, n); at most 4 distinct ones, the largest always)
    at all grid nodes or ``max_nodes`` random ones, with the box's centre and ``samples``
    random points per box. Sampling can refute monotonicity, never prove it. Returns None
    when nothing is refuted, else a dict (node, ebar, sample, value, corner range).
    """
    ebars = np.unique(np.atleast_2d(np.asarray(ebars, float)), axis=0)
    if len(ebars) > 4:
        order = np.argsort(ebars.sum(1))
        ebars = ebars[order[np.linspace(0, len(order) - 1, 4).round().astype(int)]]
    states = grid.states(np.float32).reshape(-1, grid.ndim)
    rng = np.random.default_rng(seed)
    if len(states) > max_nodes:
        states = states[rng.choice(len(states), max_nodes, replace=False)]
    law = jax.jit(jax.vmap(lambda s: jnp.clip(jnp.atleast_1d(controller.one(s)), u_lo, u_hi)))
    x = tuple(jnp.asarray(states[:, k]) for k in range(grid.ndim))
    for e in ebars:
        if not np.any(e > 0):
            continue
        lo, hi, _, _ = corner_range(controller.one, x, jnp.asarray(e, jnp.float32), u_lo, u_hi)
        lo, hi = np.asarray(lo), np.asarray(hi)
        offs = np.concatenate([np.zeros((1, grid.ndim)), rng.uniform(-1, 1, (samples, grid.ndim))]) * e
        tol = 1e-5 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
        for o in offs:
            pts = (states + o).astype(np.float32)
            u = np.asarray(law(jnp.asarray(pts)))
            bad = (u < lo - tol) | (u > hi + tol)
            if np.any(bad):
                i, j = np.argwhere(bad)[0]
                return {"node": states[i].tolist(), "ebar": e.tolist(), "sample": pts[i].tolist(),
                        "value": float(u[i, j]), "corner_range": [float(lo[i, j]), float(hi[i, j])],
                        "component": int(j)}
    return None


def _refuted_warning(controller, found) -> str:
    return (f"controller {controller.name!r} is declared monotone, but at the node {found['node']} with error "
            f"half-widths {found['ebar']} the estimate {found['sample']} gives u[{found['component']}] = "
            f"{found['value']:.6g} outside the corner range {found['corner_range']}: the corners would be unsound. "
            "Falling back to the conservative interval inclusion of the law; declare monotone=False to silence this.")


MONOTONE_NOTE = "exact for a monotone law; monotonicity checked by sampling the grid's error boxes, not proven"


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
    import dataclasses
    import warnings

    from ..controllers.analytic import AnalyticController

    err = as_error(error)
    if times is None:
        if not err.time_invariant:
            raise ValueError("a time-varying error bound needs control-set times (forward, in s, from 0 to "
                             "the horizon)")
        times = np.zeros(1)
    times = np.atleast_1d(np.asarray(times, dtype=float))
    if times.ndim != 1 or not np.all(np.isfinite(times)) or np.any(np.diff(times) <= 0):
        raise ValueError(f"control-set times must be finite and strictly increasing, got {times.tolist()}")
    if np.any(times < 0):
        raise ValueError(f"control-set times are forward times (>= 0 s), got {times.tolist()}")
    check_controller(controller, grid, dynamics)
    ebars = slice_boxes(err, times, grid.ndim)
    u_lo, u_hi = _limits(dynamics, controller, grid)
    note = ""
    if isinstance(controller, AnalyticController) and controller.monotone:
        found = refute_monotone(controller, grid, ebars, u_lo, u_hi)
        if found is not None:
            warnings.warn(_refuted_warning(controller, found), UserWarning, stacklevel=2)
            controller = dataclasses.replace(controller, monotone=False)
            note = "; declared monotone, refuted by sampling"
        else:
            note = f" ({MONOTONE_NOTE})"
    raw = _slices(controller, err, grid, times, ebars, u_lo, u_hi, nn_method, nn_bound, progress, parallel,
                  cell_subdivision, table_bound)
    exact = bool(raw.exact) and bool(err.time_invariant)
    how = raw.method + note
    if len(times) > 1 and not err.time_invariant:
        how += "; each slice on the sup of the bound over its interval [t_k, t_k+1] (conservative)"
    return dataclasses.replace(raw, exact=exact, method=how,
                               built_for=_built_for(err, times, ebars, grid, controller, u_lo, u_hi))


def check_controller(controller, grid: Grid, dynamics=None) -> int:
    """The controller's number of outputs m, after refusing one whose output count differs
    from the dynamics' controls or which reads a state component the grid lacks (an
    out-of-bounds index: JAX would clamp it silently)."""
    from jax.experimental import checkify

    from ..controllers.analytic import AnalyticController

    n = grid.ndim
    if isinstance(controller, AnalyticController):
        x0 = jnp.asarray(0.5 * (np.asarray(grid.lo) + np.asarray(grid.hi)), jnp.float32)
        try:
            err, out = checkify.checkify(controller.one, errors=checkify.index_checks)(x0)
        except (TypeError, ValueError, IndexError) as exc:
            raise ValueError(f"the controller {controller.name!r} fails on a state of the grid's {n} components: "
                             f"{exc}") from exc
        except Exception:  # a primitive checkify cannot instrument: the shape check alone
            err, out = None, jax.eval_shape(controller.one, x0)
        msg = None if err is None else err.get()
        if msg:
            raise ValueError(f"the controller {controller.name!r} indexes outside an array on a state of the grid's "
                             f"{n} components ({msg.strip()}): does it read a state component the grid lacks? "
                             "Give a grid axis for every component it reads")
        if out.ndim != 1:
            raise ValueError(f"the controller {controller.name!r} returns shape {out.shape}; give a scalar or (m,)")
        m = int(out.shape[0])
    elif hasattr(controller, "n_inputs"):
        if controller.n_inputs != n:
            raise ValueError(f"the network takes {controller.n_inputs} inputs, the grid has {n} axes")
        m = int(controller.m)
    elif hasattr(controller, "grid") and hasattr(controller, "m"):
        if controller.grid.ndim != n:
            raise ValueError(f"the table has {controller.grid.ndim} axes, the verification grid {n}")
        m = int(controller.m)
    else:
        return -1
    if dynamics is not None:
        m_dyn = int(np.asarray(dynamics.u_lo).shape[0])
        if m != m_dyn:
            raise ValueError(f"the controller gives {m} control(s), the dynamics take {m_dyn} (G is (n, {m_dyn})); "
                             "match the controller's outputs to the dynamics' controls")
    return m


def _slices(controller, err, grid, times, ebars, u_lo, u_hi, nn_method, nn_bound, progress, parallel,
            cell_subdivision, table_bound) -> ControlSet:
    """The set on the boxes ebars, ``exact`` meaning: each box the exact range, scalar control."""
    from ..controllers.analytic import AnalyticController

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
