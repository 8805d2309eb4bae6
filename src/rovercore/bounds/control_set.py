"""ControlSet: boxes U(x, t) = [lo, hi] ⊇ {pi(x + e) : |e| <= ebar(t)} on a grid.

Shapes: ``lo``, ``hi`` are (n_times, *grid.shape, m) at the forward sample times
``times`` (s, from 0 at the start of the horizon). With two or more times, slice k
(k < n_times - 1) stands for the whole interval [t_k, t_{k+1}]: it is computed on the
box ``perception.error_sup(error, t_k, t_{k+1})`` (the sup of ebar over the interval: exact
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

A state-dependent bound ebar(x, t) (``rovercore.state_error``) gives each node its own box:
the sup of ebar over the node's neighbourhood and the slice's interval, bounded per node by
the controller's ``node_range_bounds`` or, without one, rounded up to a few levels
(``bounds.state_sets``); such a set is conservative, and ``built_for`` also holds a digest of
the node boxes, so two bounds with one global sup are told apart.
"""

from __future__ import annotations

import itertools
import json
import warnings
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .._util import digest
from ..grid import Grid
from ..perception import as_error, describe_error, error_bound, error_sup
from ..state_error import is_state_dependent
from .range import corner_range
from .state_sets import (MAX_LEVEL_BOXES, NEIGHBOURHOOD, STATE_LEVELS, StateProvenance, box_chunks, gather,
                         node_boxes, quantise_up)
from .window import TableDomainError

__all__ = ["ControlSet", "control_set", "box_min", "to_arrays", "from_arrays", "slice_boxes",
           "controller_fingerprint", "check_provenance", "refute_monotone", "refute_range", "check_monotone_claim",
           "check_controller", "control_limits", "pair_index", "StaleControlSet", "FORMAT", "MONOTONE_NOTE",
           "state_node_boxes", "refute_node_range", "STATE_METHOD"]

# stored sets carry this marker: slice k stands for [t_k, t_{k+1}] (computed on the sup box).
# Files without it were written under the old reading (the union of two neighbouring
# slices, computed on the end boxes) and are refused.
FORMAT = "rovercore.ControlSet/intervals-1"
"""The format marker of stored control sets (``to_arrays``); others are refused as stale."""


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
        """Number of control components."""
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
        """Method, label, times, m and what the set was built for (JSON)."""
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
    prov = cs.provenance
    if isinstance(prov, StateProvenance):
        prov = prov.as_json()  # TypeError where the inner provenance is not JSON (a table's)
    if prov is not None and not isinstance(prov, dict):
        raise TypeError(f"only JSON provenance can be stored, not {type(prov).__name__}; "
                        "recompute table control sets (they are cheap) instead of storing them")
    meta = {"format": FORMAT, "exact": bool(cs.exact), "method": cs.method, "provenance": prov,
            "built_for": cs.built_for}
    return {"lo": np.asarray(cs.lo), "hi": np.asarray(cs.hi), "times": np.asarray(cs.times),
            "meta": np.asarray(json.dumps(meta, default=lambda o: o.item() if hasattr(o, "item") else str(o)))}


def from_arrays(arrays) -> ControlSet:
    """The ControlSet of ``to_arrays`` (checked: shapes and finite, lo <= hi)."""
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


def slice_boxes(error, times, n: int) -> np.ndarray:
    """The error boxes (n_times, n) the slices are computed on: slice k < n_times - 1 on the
    sup of ebar over [t_k, t_{k+1}] (``perception.error_sup``), the last slice on the last
    interval's box again; one time: ebar at that instant."""
    times = np.asarray(times, float)
    if len(times) == 1:
        return error_bound(error, float(times[0]), n)[None]
    boxes = [error_sup(error, float(a), float(b), n) for a, b in zip(times[:-1], times[1:])]
    return np.stack(boxes + [boxes[-1]])


def controller_fingerprint(controller) -> dict:
    """What identifies a control law: ``controller.fingerprint()`` (digests of its numbers;
    settings such as its monotonicity declaration or bound methods excluded)."""
    return controller.fingerprint()


def state_node_boxes(error, grid: Grid, times) -> np.ndarray:
    """The node boxes (``bounds.state_sets.node_boxes``) a state-dependent set is computed on:
    (n_times, *grid.shape, n), or (1, *grid.shape, n) when the bound is time-invariant or there
    is one time (every slice then has the same boxes)."""
    nb = node_boxes(error, grid, times)
    if len(np.atleast_1d(times)) == 1 or error.time_invariant:
        return np.ascontiguousarray(nb[:1])
    return nb


def _built_for(err, times, boxes, grid: Grid, controller, u_lo, u_hi, extra: dict | None = None) -> str:
    rec = {**(extra or {}),"error": describe_error(err), "time_invariant_error": bool(err.time_invariant),
           "times": np.asarray(times, float).tolist(), "boxes": np.asarray(boxes, float).tolist(),
           "grid": {"lo": list(map(float, grid.lo)), "hi": list(map(float, grid.hi)), "shape": list(grid.shape),
                    "periodic_dims": list(grid.periodic_dims)},
           "controller": controller.fingerprint(),
           "u_lo": np.asarray(u_lo, float).tolist(), "u_hi": np.asarray(u_hi, float).tolist()}
    return json.dumps(rec, sort_keys=True, default=str)


def check_provenance(cs: ControlSet, error, grid: Grid, controller, dynamics, horizon: float) -> None:
    """Refuse a given ControlSet built for another error bound, grid, controller or control
    limits, or one whose times do not start at 0 and reach the horizon (ValueError naming
    the field). A hand-made set (empty ``built_for``) is accepted only with controller None
    (the set is then the model), with a warning."""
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
    if is_state_dependent(err) or "state_dependent" in rec:
        _check_node_boxes(rec, err, grid, times)
    g = rec["grid"]
    for name, mine, theirs in (("lo", grid.lo, g["lo"]), ("hi", grid.hi, g["hi"])):
        if not np.allclose(np.asarray(mine, float), np.asarray(theirs, float), rtol=0, atol=1e-9):
            raise ValueError(f"control_set grid {name}: built for {theirs}, verifying on {list(mine)}")
    if list(grid.shape) != list(g["shape"]):
        raise ValueError(f"control_set grid shape: built for {g['shape']}, verifying on {list(grid.shape)}")
    if list(grid.periodic_dims) != list(g["periodic_dims"]):
        raise ValueError(f"control_set grid periodic_dims: built for {g['periodic_dims']}, verifying on "
                         f"{list(grid.periodic_dims)}")
    mine = None if controller is None else json.loads(json.dumps(controller.fingerprint(), sort_keys=True,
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


def _check_node_boxes(rec: dict, err, grid: Grid, times) -> None:
    """Refuse a set whose per-node boxes differ from the state-dependent bound's (two bounds
    with the same global sup differ here)."""
    mine = rec.get("state_dependent")
    if mine is None or not is_state_dependent(err):
        raise ValueError("control_set error: built for a " + ("bound without" if mine is None else "state-dependent")
                         + " per-node boxes, verifying with a " + ("state-dependent" if mine is None else "global")
                         + " bound: recompute the control set for this bound")
    got = digest(state_node_boxes(err, grid, times))
    if got != mine["node_boxes_digest"]:
        raise ValueError(f"control_set error: built for a state-dependent bound whose per-node boxes have digest "
                         f"{mine['node_boxes_digest']}, the given bound's have {got} (the same kind and global sup, "
                         "other values per state): recompute the control set for this bound")


def _box_sample(ebars, max_boxes: int = 4):
    """Indices of at most ``max_boxes`` of the boxes ebars (K, n) to sample: spread over their
    sizes, the largest always."""
    if len(ebars) <= max_boxes:
        return np.arange(len(ebars))
    order = np.argsort(np.asarray(ebars, float).sum(1))
    return order[np.unique(np.linspace(0, len(order) - 1, max_boxes).round().astype(int))]


def _node_sample(grid: Grid, max_nodes: int, rng):
    """Flat indices and states (N, n) of all grid nodes, or of ``max_nodes`` random ones."""
    states = grid.states(np.float32).reshape(-1, grid.ndim)
    idx = np.arange(len(states))
    if len(states) > max_nodes:
        idx = np.sort(rng.choice(len(states), max_nodes, replace=False))
    return idx, states[idx]


def _first_outside(law, states, e, lo, hi, rng, samples: int):
    """The first sample of the clamped law over the boxes states +- e (centre and ``samples``
    random points) outside [lo, hi] (N, m), as a dict, or None."""
    e = np.asarray(e, float)
    per_node = e.ndim == 2  # one box per sampled node (N, n), else one box (n,) for all
    shape = states.shape if per_node else (states.shape[1],)
    offs = np.concatenate([np.zeros((1,) + shape), rng.uniform(-1, 1, (samples,) + shape)]) * e
    tol = 1e-5 * (1.0 + np.maximum(np.abs(lo), np.abs(hi)))
    with np.errstate(invalid="ignore"):  # infinite bounds give inf tolerances: nothing lies outside them
        for o in offs:
            pts = (states + o).astype(np.float32)
            u = np.asarray(law(jnp.asarray(pts)))
            bad = (u < lo - tol) | (u > hi + tol)
            if np.any(bad):
                i, j = np.argwhere(bad)[0]
                return {"node": states[i].tolist(), "ebar": (e[i] if per_node else e).tolist(),
                        "sample": pts[i].tolist(), "value": float(u[i, j]), "range": [float(lo[i, j]), float(hi[i, j])], "component": int(j)}
    return None


def _clamped_law(controller, u_lo, u_hi):
    return jax.jit(jax.vmap(lambda s: jnp.clip(jnp.atleast_1d(controller.one(s)), u_lo, u_hi)))


def refute_monotone(controller, grid: Grid, ebars, u_lo, u_hi, *, max_nodes: int = 2048, samples: int = 8,
                    seed: int = 0):
    """Search for a sample of the clamped law outside its corner range over an error box.

    Checks the boxes x +- ebar (ebars (K, n); at most 4 distinct ones, the largest always)
    at all grid nodes or ``max_nodes`` random ones, with the box's centre and ``samples``
    random points per box. Sampling can refute monotonicity, never prove it. Returns None
    when nothing is refuted, else a dict (node, ebar, sample, value, corner range).
    """
    ebars = np.unique(np.atleast_2d(np.asarray(ebars, float)), axis=0)
    rng = np.random.default_rng(seed)
    _, states = _node_sample(grid, max_nodes, rng)
    law = _clamped_law(controller, u_lo, u_hi)
    x = tuple(jnp.asarray(states[:, k]) for k in range(grid.ndim))
    for e in ebars[_box_sample(ebars)]:
        if not np.any(e > 0):
            continue
        lo, hi, _, _ = corner_range(controller.one, x, jnp.asarray(e, jnp.float32), u_lo, u_hi)
        found = _first_outside(law, states, e, np.asarray(lo), np.asarray(hi), rng, samples)
        if found is not None:
            found["corner_range"] = found.pop("range")
            return found
    return None


def refute_range(controller, grid: Grid, ebars, lo, hi, u_lo, u_hi, *, max_nodes: int = 2048, samples: int = 8,
                 seed: int = 0):
    """Search for a sample of the clamped law outside the bounds a ``range_bounds`` returned.

    lo, hi (K, *grid.shape, m) for the boxes ebars (K, n). Samples at most 4 of the boxes
    (the largest always) at all grid nodes or ``max_nodes`` random ones, the box's centre and
    ``samples`` random points each: it catches a wrong bound (one that ignores the error,
    say), it cannot prove one right. None when nothing is found, else a dict (node, ebar,
    sample, value, range, component).
    """
    rng = np.random.default_rng(seed)
    idx, states = _node_sample(grid, max_nodes, rng)
    law = _clamped_law(controller, u_lo, u_hi)
    m = np.shape(lo)[-1]
    for k in _box_sample(ebars):
        lo_k = np.asarray(lo[k]).reshape(-1, m)[idx]
        hi_k = np.asarray(hi[k]).reshape(-1, m)[idx]
        found = _first_outside(law, states, np.asarray(ebars[k], float), lo_k, hi_k, rng, samples)
        if found is not None:
            return found
    return None


def _refuted_warning(controller, found) -> str:
    return (f"controller {controller.name!r} is declared monotone, but at the node {found['node']} with error "
            f"half-widths {found['ebar']} the estimate {found['sample']} gives u[{found['component']}] = "
            f"{found['value']:.6g} outside the corner range {found['corner_range']}: the corners would be unsound. "
            "Falling back to the conservative interval inclusion of the law; declare monotone=False to silence this.")


MONOTONE_NOTE = "exact for a monotone law; monotonicity checked by sampling the grid's error boxes, not proven"
"""What the label of a law declared monotone (and not refuted) adds to its method."""


def check_monotone_claim(controller, grid: Grid, ebars, u_lo, u_hi, *, stacklevel: int = 2):
    """A controller's monotonicity claim checked by sampling (``refute_monotone``) on the error
    boxes ``ebars`` (K, n) at the grid's nodes, clamped to [u_lo, u_hi] (m,).

    Returns (controller, claim): claim None when the controller does not declare monotone
    (returned as it is), True when the samples do not refute it (returned as it is), False
    when they do: then a UserWarning (``stacklevel`` as for the caller's own warn) and
    ``controller.without_monotone()``, whose range is the conservative inclusion.
    """
    if not controller.monotone:
        return controller, None
    found = refute_monotone(controller, grid, ebars, u_lo, u_hi)
    if found is None:
        return controller, True
    warnings.warn(_refuted_warning(controller, found), UserWarning, stacklevel=stacklevel + 1)
    return controller.without_monotone(), False


def control_set(controller, error, grid: Grid, times=None, *, dynamics=None, progress: bool = True,
                parallel: dict | None = None, levels: int = STATE_LEVELS,
                max_level_boxes: int = MAX_LEVEL_BOXES) -> ControlSet:
    """Compute U(x, t) for a controller and an error bound on a grid.

    The boxes come from ``controller.range_bounds`` (``rovercore.controllers.Controller``):
    the corners for a law declared monotone (checked here by sampling; refuted, the
    conservative inclusion with a warning), the interval inclusion of the law by default,
    a table's or a network's own method by its settings (``ctrl.with_bounds(...)``:
    ``TableBounds``, ``NetworkBounds``).

    A state-dependent bound (``rovercore.state_error``) gives every node its own error box:
    the sup of ebar over the node's neighbourhood (``bounds.state_sets.NEIGHBOURHOOD``) and
    the slice's interval (``bounds.state_sets.node_boxes``). A controller with a per-node
    method (``node_range_bounds``: analytic laws, tables' touched cells, networks' cells)
    bounds each node's own box; otherwise the boxes are rounded up to ``levels`` levels per
    component (at most ``max_level_boxes`` distinct boxes: ``quantise_up``), ``range_bounds``
    runs once per distinct box over all nodes and each node takes its own box's bounds. Such a set is
    labelled conservative (the neighbourhood sup, and the rounding up where it is used), and
    ``built_for`` records a digest of the node boxes (``check_provenance``).

    Args:
        controller: a Controller.
        error: a BoxError, GrowingBoxError, callable bound(t) -> (n,), or a state-dependent
            bound (StateDependentError, GridError, RegionError).
        grid: the state grid.
        times: forward sample times (s); default (0,) for a constant box.
        dynamics: optional ControlAffineDynamics whose control limits clamp the law.
        progress: show progress bars of long bound computations.
        parallel: where a network's bound tiles run, {"scheduler": "inprocess" (default),
            "auto", "local" or an address, "run_dir": folder for tile files, "resume": bool}
            (``rovercore.parallel``); the window min/max runs here after gathering.
        levels, max_level_boxes: the quantisation of a state-dependent bound's node boxes
            (unused otherwise).

    Returns:
        ControlSet with lo, hi (n_times, *grid.shape, m).
    """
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
    m = check_controller(controller, grid, dynamics)
    u_lo, u_hi = control_limits(dynamics, m)
    state = is_state_dependent(err)
    if state:
        nboxes = state_node_boxes(err, grid, times)
        quant = quantise_up(nboxes, levels, max_level_boxes)
        ebars = quant.boxes.astype(float)
    else:
        ebars = slice_boxes(err, times, grid.ndim)
    controller, claim = check_monotone_claim(controller, grid, ebars, u_lo, u_hi, stacklevel=2)
    note = {None: "", True: f" ({MONOTONE_NOTE})", False: "; declared monotone, refuted by sampling"}[claim]
    if state:
        return _state_control_set(controller, err, grid, times, nboxes, quant, m, u_lo, u_hi, note, progress,
                                  parallel)
    rb = _checked_range_bounds(controller, grid, ebars, u_lo, u_hi, m, progress, parallel)
    # exact: each box the exact range, a scalar control (the Hamiltonian's min over the box is
    # then the min over errors) and a time-invariant bound (a slice holds its interval's sup box)
    exact = bool(rb.exact) and m == 1 and bool(err.time_invariant)
    how = rb.method + note
    if len(times) > 1 and not err.time_invariant:
        how += "; each slice on the sup of the bound over its interval [t_k, t_k+1] (conservative)"
    return ControlSet(rb.lo, rb.hi, jnp.asarray(times, jnp.float32), exact=exact, method=how,
                      provenance=rb.provenance, built_for=_built_for(err, times, ebars, grid, controller, u_lo, u_hi))


STATE_METHOD = "state-dependent bound"
"""The start of what a state-dependent control set's method adds to its range method."""


def _state_control_set(controller, err, grid: Grid, times, nboxes, quant, m, u_lo, u_hi, note, progress, parallel):
    """The per-node set of a state-dependent bound: the controller's own per-node method
    (``node_range_bounds``) on the node boxes ``nboxes`` where it has one, else
    ``range_bounds`` per chunk of the level boxes of ``quant`` (all nodes each), gathered per
    node and slice."""
    varies = len(times) > 1 and not err.time_invariant
    where = f"; {STATE_METHOD}: each node on the sup of ebar over {NEIGHBOURHOOD}" + (
        " and over its slice's interval [t_k, t_k+1]" if varies else "")
    node_rb = getattr(controller, "node_range_bounds", None)
    rb = node_rb(grid, nboxes, u_lo, u_hi, progress=progress, parallel=parallel) if callable(node_rb) else None
    extra = {"node_boxes_digest": quant.digest, "neighbourhood": NEIGHBOURHOOD}
    if rb is not None:
        _check_bounds(controller, rb, (len(nboxes),) + tuple(grid.shape) + (m,), "node_range_bounds")
        found = refute_node_range(controller, grid, nboxes, np.asarray(rb.lo), np.asarray(rb.hi), u_lo, u_hi)
        if found is not None:
            raise ValueError(_unsound(controller, found, "node_range_bounds"))
        lo, hi, prov = np.asarray(rb.lo), np.asarray(rb.hi), rb.provenance
        how = rb.method + note + where + ", each node's own box (conservative)"
    else:
        lo, hi, prov, how = _gathered(controller, grid, quant, m, u_lo, u_hi, progress, parallel)
        q = quant.describe()
        how = (how + note + where + f", rounded up to {'x'.join(map(str, q['levels_per_component']))} levels per "
               f"component ({q['distinct_boxes']} distinct error boxes) (conservative)")
        extra["levels"] = q["levels_per_component"]
    if lo.shape[0] != len(times):  # one set of boxes for every slice
        lo = np.broadcast_to(lo, (len(times),) + lo.shape[1:])
        hi = np.broadcast_to(hi, (len(times),) + hi.shape[1:])
    return ControlSet(jnp.asarray(lo), jnp.asarray(hi), jnp.asarray(times, jnp.float32), exact=False, method=how,
                      provenance=prov, built_for=_built_for(err, times, slice_boxes(err, times, grid.ndim), grid,
                                                            controller, u_lo, u_hi, {"state_dependent": extra}))


def _gathered(controller, grid: Grid, quant, m, u_lo, u_hi, progress, parallel):
    """(lo, hi, provenance, method): ``range_bounds`` per chunk of level boxes, each node and slice
    taking the bounds of its own level box."""
    N = int(np.prod(grid.shape))
    index = quant.index.reshape(quant.index.shape[0], N)
    out_lo = np.empty((index.shape[0], N, m), np.float32)
    out_hi = np.empty((index.shape[0], N, m), np.float32)
    parts, methods = [], []
    for k0, k1 in box_chunks(quant.count, N, m):
        try:
            rb = _checked_range_bounds(controller, grid, quant.boxes[k0:k1].astype(float), u_lo, u_hi, m, progress,
                                       parallel)
        except TableDomainError as exc:
            # the half-width a table names is a shared level box, not the node's own: say so
            top = ", ".join(f"{v:.6g}" for v in np.asarray(quant.boxes, float).max(0))
            raise ValueError(
                f"{exc}. That half-width is not the node's own error box but one of the {quant.count} rounded-up "
                "level boxes the state-dependent bound's node boxes share (bounds.state_sets.quantise_up): "
                "range_bounds evaluates every level box at every node, so the table must hold the largest level "
                f"box (half-widths {top}) around every node of the verification grid. Tabulate the controller "
                "with that margin, or bound it with range='touched' (controller.with_bounds(range='touched')), "
                "which takes each node's own box") from exc
        gather(index, k0, np.asarray(rb.lo, np.float32).reshape(k1 - k0, N, m),
               np.asarray(rb.hi, np.float32).reshape(k1 - k0, N, m), out_lo, out_hi)
        parts.append((k0, rb.provenance))
        if rb.method not in methods:
            methods.append(rb.method)
    shape = (index.shape[0],) + tuple(grid.shape) + (m,)
    prov = StateProvenance(quant.boxes, quant.index, tuple(parts), quant.describe())
    return out_lo.reshape(shape), out_hi.reshape(shape), prov, " + ".join(methods)


def _check_bounds(controller, rb, want, what: str) -> None:
    if tuple(np.shape(rb.lo)) != want or tuple(np.shape(rb.hi)) != want:
        raise ValueError(f"{type(controller).__name__}.{what} returned boxes of shape {np.shape(rb.lo)} and "
                         f"{np.shape(rb.hi)}; they must be (n_boxes, *grid.shape, m) = {want}")
    lo_np, hi_np = np.asarray(rb.lo), np.asarray(rb.hi)
    if np.isnan(lo_np).any() or np.isnan(hi_np).any() or np.any(lo_np > hi_np):
        raise ValueError(f"{type(controller).__name__}.{what} returned NaN bounds or lo > hi at "
                         f"{int(np.sum(np.isnan(lo_np) | np.isnan(hi_np) | (lo_np > hi_np)))} entries; a bound must "
                         "give lo <= hi at every node (infinite ends are allowed)")


def _unsound(controller, found, what: str) -> str:
    return (f"{type(controller).__name__}.{what} is unsound: at the node {found['node']} with error half-widths "
            f"{found['ebar']} the estimate {found['sample']} gives u[{found['component']}] = {found['value']:.6g} "
            f"outside its box {found['range']}; fix {what} (or drop it: the default is the interval inclusion of "
            "one())")


def refute_node_range(controller, grid: Grid, boxes, lo, hi, u_lo, u_hi, *, max_nodes: int = 2048,
                      samples: int = 8, seed: int = 0):
    """``refute_range`` for bounds over per-node boxes: ``boxes`` (K, *grid.shape, n), lo, hi
    (K, *grid.shape, m). Samples at most 4 of the K slices, all nodes or ``max_nodes`` random
    ones, each node's box centre and ``samples`` random points. None, or a dict as
    ``refute_range``'s."""
    rng = np.random.default_rng(seed)
    idx, states = _node_sample(grid, max_nodes, rng)
    law = _clamped_law(controller, u_lo, u_hi)
    n, m = grid.ndim, np.shape(lo)[-1]
    K = len(boxes)
    for k in np.unique(np.linspace(0, K - 1, min(K, 4)).round().astype(int)):
        e = np.asarray(boxes[k], float).reshape(-1, n)[idx]
        found = _first_outside(law, states, e, np.asarray(lo[k]).reshape(-1, m)[idx],
                               np.asarray(hi[k]).reshape(-1, m)[idx], rng, samples)
        if found is not None:
            return found
    return None


def _checked_range_bounds(controller, grid: Grid, ebars, u_lo, u_hi, m: int, progress, parallel):
    """``controller.range_bounds`` over the boxes ebars (K, n), refused when its shapes are wrong,
    it gives NaN or lo > hi, or a sample of the law leaves it (``refute_range``)."""
    rb = controller.range_bounds(grid, ebars, u_lo, u_hi, progress=progress, parallel=parallel)
    _check_bounds(controller, rb, (len(ebars),) + tuple(grid.shape) + (m,), "range_bounds")
    # a bound that a sample of the law leaves is unsound, whoever computed it: refuse it
    found = refute_range(controller, grid, ebars, np.asarray(rb.lo), np.asarray(rb.hi), u_lo, u_hi)
    if found is not None:
        raise ValueError(_unsound(controller, found, "range_bounds"))
    return rb


def check_controller(controller, grid: Grid, dynamics=None) -> int:
    """The controller's number of outputs m (``controller.check``: refuses one whose output
    count differs from the dynamics' controls or which does not fit the grid)."""
    if not callable(getattr(controller, "check", None)) or not callable(getattr(controller, "range_bounds", None)):
        raise TypeError(f"{type(controller).__name__} is not a controller: subclass "
                        "rovercore.controllers.Controller and give one(xhat) and describe()")
    return int(controller.check(grid, dynamics))


def control_limits(dynamics, m: int):
    """Actuator limits u_lo, u_hi (m,) that clamp the controller (infinite without dynamics)."""
    if dynamics is not None:
        return jnp.asarray(dynamics.u_lo, jnp.float32), jnp.asarray(dynamics.u_hi, jnp.float32)
    return jnp.full((m,), -jnp.inf), jnp.full((m,), jnp.inf)
