"""Three-valued verdicts by grid refinement: safe, unsafe, unresolved.

A grid solution of the HJ PDE carries numerical error, and the one-grid margin rule (one cell
diagonal x |grad V|, ``falsify.soundness_report``) cannot see an error that leaves V flat, such
as a failure feature thinner than a cell. ``refine(verification, factors=(1.5,))`` solves the
same problem again on finer grids (the control set recomputed there, from the verification's
``problem`` record), reads every grid's V at the coarse grid's nodes and classifies each node:

* **safe**: V > its margin on every grid (the margin of grid k at x is grid k's cell
  diagonal times |grad V_k(x)|, plus an optional absolute ``margin`` in V's units);
* **unsafe**: V <= 0 on every grid (in the BRT everywhere), or a falsified state;
* **unresolved**: everything else: the grids disagree, or |V| lies within a margin.

``Refinement.is_safe`` is True only for the first class. With three or more grids the
observed convergence order of V near the zero level set is estimated Richardson-style from
the differences between successive grids. See docs/concepts/refinement.md.

Band refinement (``band=True``): the finer grids are solved only on sub-domains covering
the coarse zero level set (the nodes within ``band_cells`` coarse cells of a sign change of
V, and those within their own margin), each a box of the finer grid. A layer of nodes (the
upwind stencil's width) along every bounded face of a box is held at the minimum of the
coarse solution over its saved times there (an obstacle and a target at once). Under the
comparison principle that boundary data lies below the coarse solution at every saved time,
so the band's V is a lower bound of the Dirichlet problem with the coarse values as boundary
data: it errs towards unsafe. Outside the band only the coarse grid speaks (the band assumes
the coarse zero level set is in the right place up to ``band_cells`` cells; a failure
feature the coarse grid misses entirely, far from its zero level set, is found by a global
refinement only).

Times: ``t`` is a forward time in [0, T] (s), as in ``Verification.at``.
"""

from __future__ import annotations

import math
import time
import warnings
from dataclasses import dataclass, field, replace

import numpy as np
from scipy import ndimage

from . import _util
from .grid import Grid
from .hj.solve import ACCURACY, solve
from .hj.upwind import STENCIL_WIDTH
from .value import node_gradient
from .verification import Verification, _hamiltonian, check_stable, failure_on_grid, verify

__all__ = ["Refinement", "refine", "refined_grid", "observed_order", "CLASSES", "SAFE", "UNSAFE", "UNRESOLVED"]

SAFE = 1
"""Class code of a safe state (``Refinement.classes``): V above its margin on every grid."""
UNRESOLVED = 0
"""Class code of an unresolved state: the grids disagree or |V| lies within a margin."""
UNSAFE = -1
"""Class code of an unsafe state: in the BRT on every grid, or falsified."""
CLASSES = {SAFE: "safe", UNSAFE: "unsafe", UNRESOLVED: "unresolved"}
"""Class code -> name."""

# the obstacle's "no obstacle" value (finite: the solver refuses non-finite arrays)
_NO_OBSTACLE = -1e30


def refined_grid(grid: Grid, factor: float) -> Grid:
    """``grid``'s domain with every spacing divided by at least ``factor`` (> 1): n - 1 cells
    become ceil((n - 1) factor) on a bounded axis, n become ceil(n factor) on a periodic one."""
    f = float(factor)
    if not (math.isfinite(f) and f > 1.0):
        raise ValueError(f"a refinement factor must be a finite number > 1 (the spacing is divided by it), "
                         f"got {factor!r}")
    shape = [int(math.ceil(n * f - 1e-9)) if grid.is_periodic(i) else int(math.ceil((n - 1) * f - 1e-9)) + 1
             for i, n in enumerate(grid.shape)]
    return grid.with_shape(shape)


def observed_order(h, errors) -> float | None:
    """The order p with (h0^p - h1^p) / (h1^p - h2^p) = e01 / e12 (Richardson): ``h`` the three
    grids' cell sizes (decreasing), ``errors`` = (e01, e12) the mean |V_k - V_k+1| between
    successive grids. None when the differences do not shrink (no convergence observed) or a
    difference is 0; the order is searched in [0.05, 12] (clipped there)."""
    h0, h1, h2 = (float(v) for v in h)
    e01, e12 = (float(v) for v in errors)
    if not (h0 > h1 > h2 > 0) or not (e01 > 0 and e12 > 0) or not (np.isfinite(e01) and np.isfinite(e12)):
        return None
    target = e01 / e12

    def ratio(p):
        return (h0 ** p - h1 ** p) / (h1 ** p - h2 ** p)

    lo, hi = 0.05, 12.0
    if target <= ratio(lo):
        return None if target <= 1.0 else lo
    if target >= ratio(hi):
        return hi
    for _ in range(80):  # the ratio increases with p
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if ratio(mid) < target else (lo, mid)
    return 0.5 * (lo + hi)


@dataclass(frozen=True)
class _Piece:
    """One solve's V at time t on (part of) a grid; ``valid`` (lo, hi) is the box where it
    answers (the band's boxes less their held layer), None for the whole grid."""

    grid: Grid
    values: np.ndarray
    valid: tuple | None = None

    def at(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(V, |grad V|) at states x (B, n); NaN where this piece does not answer."""
        v = np.asarray(self.grid.interpolate(self.values, x, out_of_bounds="nan"), float)
        g = np.asarray(self.grid.interpolate(node_gradient(self.grid, self.values), x, out_of_bounds="nan"), float)
        g = np.linalg.norm(g, axis=-1)
        if self.valid is not None:
            lo, hi = self.valid
            ok = np.ones(len(x), bool)
            for i in range(self.grid.ndim):
                if not self.grid.is_periodic(i):
                    ok &= (x[:, i] >= lo[i] - 1e-9) & (x[:, i] <= hi[i] + 1e-9)
            v, g = np.where(ok, v, np.nan), np.where(ok, g, np.nan)
        return v, g


def _value_and_margin(pieces, x, diag, extra):
    v = np.full(len(x), np.nan)
    m = np.full(len(x), np.nan)
    for p in pieces:
        pv, pg = p.at(x)
        take = np.isfinite(pv) & ~np.isfinite(v)
        v[take], m[take] = pv[take], diag * np.where(np.isfinite(pg[take]), pg[take], 0.0) + extra
    return v, m


def _classes(values, margins) -> np.ndarray:
    """Codes (B,) from values and margins (K, B), grid 0 the coarse one. Every grid that
    answers at a state votes (a band solve may not reach it): a state no finer grid answers
    (outside the band) keeps the coarse grid's verdict."""
    v, m = np.asarray(values), np.asarray(margins)
    answered = np.isfinite(v)
    safe = np.all(~answered | (v > m), axis=0)
    unsafe = np.all(~answered | (v <= 0), axis=0)
    out = np.full(v.shape[1], UNRESOLVED, np.int8)
    out[safe] = SAFE
    out[unsafe] = UNSAFE
    out[~np.isfinite(v[0])] = UNRESOLVED  # off the coarse grid: nothing is known
    return out


@dataclass(frozen=True)
class Refinement:
    """The three-valued verdict of ``refine``: classes at the coarse grid's nodes at time t.

    Attributes:
        grids: the grids, coarse first (``grids[0]`` is the verification's).
        factors: the refinement factors of grids[1:] (each divides the coarse spacing).
        t: the forward time of the verdict (s).
        values: (K, *coarse shape) V of each grid at the coarse nodes (NaN where a band solve
            did not reach), V's units.
        margins: (K, *coarse shape) each grid's margin there (cell diagonal x |grad V| + the
            absolute ``margin``), V's units.
        classes: (*coarse shape) int8 codes: SAFE 1, UNRESOLVED 0, UNSAFE -1.
        band: None (global refinement) or what the band was: its nodes, boxes, widths.
        falsified: (N, n) falsified states (confirmed witnesses) given to ``refine``; they
            are unsafe whatever the grids say.
        falsified_classes: (N,) the class the grids alone give those states.
        convergence: the observed order near the zero level set and the differences it
            came from (three grids or more), else a note.
        description: JSON-ready account (solves, times, the rule).
        verifications: the finer grids' Verifications (global refinement) or None (band).
    """

    grids: tuple
    factors: tuple
    t: float
    values: np.ndarray = field(repr=False)
    margins: np.ndarray = field(repr=False)
    classes: np.ndarray = field(repr=False)
    band: dict | None
    falsified: np.ndarray = field(repr=False)
    falsified_classes: np.ndarray = field(repr=False)
    convergence: dict
    description: dict = field(default_factory=dict)
    verifications: tuple | None = field(default=None, repr=False, compare=False)
    pieces: tuple = field(default=(), repr=False, compare=False)
    extra_margin: float = 0.0

    @property
    def grid(self) -> Grid:
        """The coarse grid (the verification's), where the classes live."""
        return self.grids[0]

    def counts(self) -> dict:
        """Node counts per class {"safe", "unsafe", "unresolved"}."""
        c = np.asarray(self.classes)
        return {name: int((c == code).sum()) for code, name in CLASSES.items()}

    def volumes(self) -> dict:
        """Volume per class (node count x the coarse cell volume, state units)."""
        return {name: n * self.grid.cell_volume for name, n in self.counts().items()}

    def values_at(self, x) -> tuple[np.ndarray, np.ndarray]:
        """(V, margin), each (K, ...): every grid's V at states x (..., n) and its margin there
        (multilinear on that grid; NaN where a band solve does not reach), V's units."""
        x = np.asarray(x, float)
        flat = x.reshape(-1, self.grid.ndim)
        vals, margins = [], []
        for k, pieces in enumerate(self.pieces):
            diag = math.hypot(*self.grids[k].spacing)
            v, m = _value_and_margin(pieces, flat, diag, self.extra_margin)
            vals.append(v)
            margins.append(m)
        shape = (len(self.pieces),) + x.shape[:-1]
        return np.stack(vals).reshape(shape), np.stack(margins).reshape(shape)

    def classify(self, x) -> np.ndarray:
        """Class codes (...) of states x (..., n) by the same rule as the nodes (V and
        margins interpolated on each grid); falsified states are not looked up here."""
        x = np.asarray(x, float)
        v, m = self.values_at(x)
        k = v.shape[0]
        return _classes(v.reshape(k, -1), m.reshape(k, -1)).reshape(x.shape[:-1])

    def is_safe(self, x) -> np.ndarray:
        """True only where the states x (..., n) are in the safe class."""
        return np.asarray(self.classify(x) == SAFE)

    def soundness(self) -> dict:
        """The falsified states by the class the grids give them: ``falsified_in_safe`` must
        be 0 (a confirmed witness inside "safe" is a soundness failure)."""
        c = np.asarray(self.falsified_classes)
        return {"falsified": int(len(c)), "falsified_in_safe": int((c == SAFE).sum()),
                "falsified_in_unresolved": int((c == UNRESOLVED).sum()),
                "falsified_in_unsafe": int((c == UNSAFE).sum())}

    def to_json(self) -> dict:
        """Counts, volumes, the convergence estimate, the band and the falsified states' classes."""
        return {"t_s": self.t, "grids": [g.describe() for g in self.grids], "factors": list(self.factors),
                "counts": self.counts(), "volumes": self.volumes(), "convergence": self.convergence,
                "band": self.band, "soundness": self.soundness(), "margin": self.extra_margin,
                "description": self.description}

    def describe(self) -> dict:
        """A short JSON account: grids, counts, volumes, the order and the soundness counts."""
        return {"grids": [list(g.shape) for g in self.grids], "band": self.band is not None, "counts": self.counts(),
                "volumes": self.volumes(), "order": self.convergence.get("order"), "soundness": self.soundness()}

    def report_lines(self) -> list[str]:
        """Report lines: the classes' volumes and node counts, the order, the soundness count."""
        n, vol = self.counts(), self.volumes()
        shapes = " -> ".join("x".join(map(str, g.shape)) for g in self.grids)
        lines = [f"refinement ({'band' if self.band else 'global'}; grids {shapes}) at t = {self.t:g} s: "
                 + ", ".join(f"{k} {n[k]} nodes ({vol[k]:.4g})" for k in ("safe", "unsafe", "unresolved"))]
        conv = self.convergence
        if conv.get("order") is not None:
            lines.append(f"observed convergence order near the zero level set: {conv['order']:.2f} "
                         f"({conv['nodes']} nodes; finest grid's estimated error {conv['finest_error']:.3g})")
        else:
            lines.append(f"convergence order: {conv.get('note', 'not estimated')}")
        s = self.soundness()
        if s["falsified"]:
            lines.append(f"falsified states: {s['falsified_in_safe']} in 'safe' (must be 0), "
                         f"{s['falsified_in_unresolved']} unresolved, {s['falsified_in_unsafe']} unsafe")
        return lines

    def save(self, path: str) -> str:
        """Write the classes, values and margins (``path``.npz) and ``to_json`` (``path``.json),
        each atomically; returns the npz path."""
        root = path[:-4] if path.endswith(".npz") else path
        _util.write_json(root + ".json", self.to_json())
        return _util.write_npz(root + ".npz", {"classes": np.asarray(self.classes),
                                               "values": np.asarray(self.values, np.float32),
                                               "margins": np.asarray(self.margins, np.float32),
                                               "falsified": np.asarray(self.falsified, float),
                                               "falsified_classes": np.asarray(self.falsified_classes)})


# ------------------------------------------------------------------ the problem record
def _problem(ver: Verification, failure):
    p = ver.problem
    if not p:
        raise ValueError("refine needs the verification's problem record (dynamics, controller, error, failure); "
                         "a loaded verification has none: verify again, then refine")
    if p.get("controller") is None:
        raise ValueError("refine recomputes the control set on each finer grid from the controller; this "
                         "verification was given a hand-made control set (controller=None): verify with the "
                         "controller instead")
    failure = p["failure"] if failure is None else failure
    if not callable(failure):
        raise ValueError("refine needs the failure set as a JAX function of one state (l(x), l <= 0 failure) to "
                         "evaluate it on the finer grids; the verification was given an array on its grid: pass "
                         "refine(..., failure=l_fn)")
    desc = ver.description
    scheme = desc.get("scheme", {})
    outside = desc.get("outside", {}).get("rule", "failure")
    max_principle = scheme.get("max_principle", "off") != "off"
    cs_times = None if ver.control_set is None else np.asarray(ver.control_set.times, float)
    # the coarse answer's method on every grid: a control set where it had one, else verify's choice
    method = "auto" if ver.control_set is None else "control_set"
    return p, failure, outside, max_principle, cs_times, method


# ------------------------------------------------------------------ the band
def _band_mask(v: np.ndarray, grid: Grid, cells: int, margin: np.ndarray) -> np.ndarray:
    """Nodes within ``cells`` nodes of a sign change of v (periodic axes wrap), and those
    with |v| within their margin."""
    pos = v > 0
    change = np.zeros(v.shape, bool)
    for i in range(grid.ndim):
        if grid.is_periodic(i):
            nb = np.roll(pos, -1, i)
            c = pos != nb
            change |= c | np.roll(c, 1, i)
        else:
            a = np.take(pos, range(0, v.shape[i] - 1), axis=i)
            b = np.take(pos, range(1, v.shape[i]), axis=i)
            c = a != b
            pad_lo = [(0, 0)] * v.ndim
            pad_lo[i] = (1, 0)
            pad_hi = [(0, 0)] * v.ndim
            pad_hi[i] = (0, 1)
            change |= np.pad(c, pad_hi) | np.pad(c, pad_lo)
    mask = change
    structure = np.ones((3,) * grid.ndim, bool)
    for _ in range(int(cells)):
        grown = mask.copy()
        for i in grid.periodic_dims:  # wrap the periodic axes before growing
            grown |= np.roll(mask, 1, i) | np.roll(mask, -1, i)
        mask = ndimage.binary_dilation(grown, structure=structure)
    return mask | (np.abs(v) <= margin)


def _band_boxes(mask: np.ndarray, grid: Grid, pad: int) -> list[tuple[list[int], list[int]]]:
    """Index boxes (lo, hi inclusive, coarse nodes) covering ``mask``: one per connected
    component, grown by ``pad`` nodes on the bounded axes (full range on periodic ones),
    overlapping boxes merged."""
    labels, n = ndimage.label(mask, structure=np.ones((3,) * grid.ndim, bool))
    boxes = []
    for sl in ndimage.find_objects(labels):
        lo = [0 if grid.is_periodic(i) else max(s.start - pad, 0) for i, s in enumerate(sl)]
        hi = [grid.shape[i] - 1 if grid.is_periodic(i) else min(s.stop - 1 + pad, grid.shape[i] - 1)
              for i, s in enumerate(sl)]
        boxes.append((lo, hi))
    merged = True
    while merged:
        merged = False
        for a in range(len(boxes)):
            for b in range(a + 1, len(boxes)):
                (la, ha), (lb, hb) = boxes[a], boxes[b]
                if all(la[i] <= hb[i] + 1 and lb[i] <= ha[i] + 1 for i in range(grid.ndim)):
                    boxes[a] = ([min(la[i], lb[i]) for i in range(grid.ndim)],
                                [max(ha[i], hb[i]) for i in range(grid.ndim)])
                    del boxes[b]
                    merged = True
                    break
            if merged:
                break
    return boxes


def _sub_grid(coarse: Grid, fine: Grid, lo_idx, hi_idx) -> tuple[Grid, list]:
    """The finer grid's nodes covering the coarse index box: (sub-grid, per axis the fine
    index range (start, stop))."""
    lo, hi, shape, ranges = [], [], [], []
    for i in range(coarse.ndim):
        if coarse.is_periodic(i):
            lo.append(fine.lo[i]), hi.append(fine.hi[i]), shape.append(fine.shape[i])
            ranges.append((0, fine.shape[i]))
            continue
        x0 = coarse.axes[i][lo_idx[i]]
        x1 = coarse.axes[i][hi_idx[i]]
        d = fine.spacing[i]
        j0 = int(math.floor((x0 - fine.lo[i]) / d + 1e-9))
        j1 = int(math.ceil((x1 - fine.lo[i]) / d - 1e-9))
        j0, j1 = max(j0, 0), min(j1, fine.shape[i] - 1)
        lo.append(fine.axes[i][j0]), hi.append(fine.axes[i][j1]), shape.append(j1 - j0 + 1)
        ranges.append((j0, j1 + 1))
    return Grid(lo, hi, shape, coarse.periodic_dims), ranges


def _band_solve(ver, fine: Grid, boxes, p, failure, cs_times, max_principle, t, progress, outside, method):
    """V at forward time t on each band box of ``fine`` (pieces) and the boxes' record."""
    T = ver.horizon
    coarse = ver.grid
    # chunk ends: the coarse solution's saved solver times (0 down to -T) down to the verdict's time
    s_saved = np.sort(np.asarray(ver.value.times, float))[::-1]
    s_end = t - T
    ends = np.unique(np.concatenate([s_saved[s_saved > s_end], [s_end]]))[::-1]
    accuracy = p["accuracy"]
    layer = STENCIL_WIDTH[_upwind(accuracy)]
    pieces, record = [], []
    for lo_idx, hi_idx in boxes:
        sub, _ = _sub_grid(coarse, fine, lo_idx, hi_idx)
        for i in range(sub.ndim):
            if not sub.is_periodic(i) and sub.shape[i] < 2 * layer + 2:
                raise ValueError(f"band box on axis {i} has {sub.shape[i]} nodes of the finer grid, fewer than the "
                                 f"held layers need ({2 * layer + 2}); raise band_pad or band_cells")
        states = sub.states(np.float64).reshape(-1, sub.ndim)
        held = np.zeros(sub.shape, bool)
        # a face inside the domain is held; on the domain's own face, the rule "exit" keeps the
        # solver's extrapolation (as the global solve does) and "failure" holds the coarse values,
        # which carry its marked boundary nodes
        free = [(outside == "exit" and lo_idx[i] == 0, outside == "exit" and hi_idx[i] == coarse.shape[i] - 1)
                for i in range(sub.ndim)]
        for i in range(sub.ndim):
            if sub.is_periodic(i):
                continue
            idx = [slice(None)] * sub.ndim
            if not free[i][0]:
                idx[i] = slice(0, layer)
                held[tuple(idx)] = True
            if not free[i][1]:
                idx[i] = slice(sub.shape[i] - layer, sub.shape[i])
                held[tuple(idx)] = True

        def coarse_at(s):  # the coarse V at solver time s on the box's nodes
            vs = np.asarray(ver.value._slice(s), float)
            return np.asarray(coarse.interpolate(vs, states, out_of_bounds="nan"), float).reshape(sub.shape)

        ham, _, _, _ = _hamiltonian(p["dynamics"], p["controller"], p["error"], sub, T, cs_times, method)
        v = failure_on_grid(failure, sub)
        l_ref = v  # the stability check's range: l and the held values
        steps = 0
        prev = coarse_at(ends[0])
        for s0, s1 in zip(ends[:-1], ends[1:]):
            nxt = coarse_at(s1)
            clamp = np.minimum(prev, nxt)  # held over [s1, s0]: at or below the coarse values at both ends
            v0 = np.where(held, clamp, v)
            l_ref = np.minimum(l_ref, v0)
            vf = solve(ham, sub, v0, [s0, s1], mode="brt", accuracy=accuracy, max_principle=max_principle,
                       progress=progress, obstacle=np.where(held, clamp, _NO_OBSTACLE))
            v = np.asarray(vf.values[-1], float)
            steps += int(vf.metadata.get("steps") or 0)
            prev = nxt
        check_stable(v[None], l_ref, accuracy)
        v_t = v
        valid_lo = [sub.lo[i] if sub.is_periodic(i) or free[i][0] else sub.axes[i][layer] for i in range(sub.ndim)]
        valid_hi = [sub.hi[i] if sub.is_periodic(i) or free[i][1] else sub.axes[i][-layer - 1]
                    for i in range(sub.ndim)]
        pieces.append(_Piece(sub, v_t, (valid_lo, valid_hi)))
        record.append({"grid": sub.describe(), "nodes": sub.size, "held_nodes": int(held.sum()),
                       "intervals": len(ends) - 1, "steps": steps})
    return tuple(pieces), record


def _upwind(accuracy: str) -> str:
    return ACCURACY[accuracy][0]


# ------------------------------------------------------------------ refine
def refine(verification: Verification, factors=(1.5,), *, t: float = 0.0, band: bool = False,
           band_cells: int = 3, band_pad: int = 4, margin: float = 0.0, falsified=None, failure=None,
           progress: bool = True) -> Refinement:
    """Classify the coarse grid's nodes as safe / unsafe / unresolved by re-solving on finer grids.

    Args:
        verification: a Verification from ``verify`` (its ``problem`` record: dynamics,
            controller, error, failure, accuracy; the scheme, limiter and rule for leaving
            the grid are read from its description).
        factors: one or more numbers > 1, increasing; each finer grid divides the coarse
            spacing by it (``refined_grid``). Three grids (two factors) or more give the
            observed convergence order.
        t: forward time of the verdict (s), in [0, T].
        band: solve the finer grids only on boxes around the coarse zero level set (see the
            module docstring) instead of the whole domain.
        band_cells: the band's half-width in coarse cells around a sign change of V.
        band_pad: coarse nodes added around the band on each side of a box (the held layer
            sits in this padding).
        margin: an absolute margin (V's units, >= 0) added to every grid's cell margin.
        falsified: confirmed-unsafe states: an (N, n) array, or a Falsification (its
            ``states[falsified]``); they are counted "unsafe" and their grid class is kept
            for the soundness count.
        failure: l(x) as a JAX function of one state, when the verification was given l as
            an array on its grid.
        progress: progress bars (the solves' own and one over the grids).

    Returns:
        Refinement.
    """
    t0 = time.perf_counter()
    p, failure, outside, max_principle, cs_times, method = _problem(verification, failure)
    T = verification.horizon
    t = float(t)
    if not (0.0 <= t <= T):
        raise ValueError(f"t must be a forward time in [0, {T}] s, got {t}")
    fs = tuple(float(f) for f in np.atleast_1d(np.asarray(factors, float)))
    if not fs or any(b <= a for a, b in zip(fs, fs[1:])):
        raise ValueError(f"factors must be one or more increasing numbers > 1, got {factors!r}")
    margin = float(margin)
    if not (math.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be a finite number >= 0 (V's units), got {margin!r}")
    if band and p.get("controller_period") is not None:
        raise ValueError("band refinement solves the continuous loop on its boxes and does not model a sampled-data "
                         "(zero-order hold) verification: refine it with band=False")
    if int(band_cells) < 0 or int(band_pad) < 0:
        raise ValueError(f"band_cells and band_pad must be >= 0, got {band_cells} and {band_pad}")
    coarse = verification.grid
    fstates = _falsified_states(falsified, coarse.ndim)
    grids = (coarse,) + tuple(refined_grid(coarse, f) for f in fs)
    x = coarse.states(np.float64).reshape(-1, coarse.ndim)
    v_c = np.asarray(verification.value._slice(t - T), float)
    pieces = [(_Piece(coarse, v_c),)]
    diag_c = math.hypot(*coarse.spacing)
    vc_nodes, mc_nodes = _value_and_margin(pieces[0], x, diag_c, margin)
    band_rec, verifications, solves = None, [], []
    boxes = None
    if band:
        bmask = _band_mask(v_c, coarse, band_cells, mc_nodes.reshape(coarse.shape))
        boxes = _band_boxes(bmask, coarse, band_pad)
        band_rec = {"nodes": int(bmask.sum()), "cells": int(band_cells), "pad": int(band_pad),
                    "boxes": [{"lo_index": lo, "hi_index": hi} for lo, hi in boxes],
                    "treatment": ("boxes of the finer grid; a layer of the upwind stencil's width along each "
                                  "bounded face held at the coarse solution's minimum over its saved times "
                                  "(boundary data below the coarse values: errs towards unsafe)")}
    whole = bool(boxes) and len(boxes) == 1 and all(
        boxes[0][0][i] == 0 and boxes[0][1][i] == coarse.shape[i] - 1 for i in range(coarse.ndim))
    if whole:  # a box as large as the domain is the global solve, without the held intervals
        band_rec["treatment"] = "the band's one box covers the whole domain: solved globally"
    bar = _util.progress_bar(len(fs), progress, "refinement grids")
    for g in grids[1:]:
        ts = time.perf_counter()
        if band and not whole:
            if boxes:
                pc, rec = _band_solve(verification, g, boxes, p, failure, cs_times, max_principle, t, progress,
                                      outside, method)
            else:
                pc, rec = (), []
            pieces.append(pc)
            solves.append({"grid": g.describe(), "boxes": rec, "seconds": time.perf_counter() - ts})
        else:
            period = {} if p.get("controller_period") is None else {"controller_period": p["controller_period"]}
            fine = verify(p["dynamics"], p["controller"], p["error"], g, failure, T, times=[t],
                          accuracy=p["accuracy"], method=method, control_set_times=cs_times, saved_slices=2,
                          max_principle=max_principle, outside=outside, progress=progress, **period)
            verifications.append(fine)
            pieces.append((_Piece(g, np.asarray(fine.value._slice(t - T), float)),))
            solves.append({"grid": g.describe(), "answer": fine.description["answer"],
                           "seconds": time.perf_counter() - ts})
        bar.update()
    bar.close()
    vals, margins = [vc_nodes], [mc_nodes]
    for k in range(1, len(grids)):
        v, m = _value_and_margin(pieces[k], x, math.hypot(*grids[k].spacing), margin)
        vals.append(v)
        margins.append(m)
    vals, margins = np.stack(vals), np.stack(margins)
    classes = _classes(vals, margins).reshape(coarse.shape)
    conv = _convergence(grids, vals, v_c, coarse, band_cells)
    result = Refinement(grids=grids, factors=fs, t=t, values=vals.reshape((len(grids),) + coarse.shape),
                        margins=margins.reshape((len(grids),) + coarse.shape), classes=classes, band=band_rec,
                        falsified=fstates, falsified_classes=np.zeros(0, np.int8), convergence=conv,
                        verifications=tuple(verifications) or None, pieces=tuple(pieces),
                        extra_margin=margin)
    fcls = result.classify(fstates) if len(fstates) else np.zeros(0, np.int8)
    desc = {"rule": ("safe: V > margin on every grid; unsafe: V <= 0 on every grid, or falsified; unresolved: the "
                     "rest. margin of grid k at x: its cell diagonal x |grad V_k(x)| + margin"),
            "outside": outside, "accuracy": p["accuracy"], "max_principle": max_principle,
            "answer": verification.description.get("answer"), "solves": solves,
            "seconds": time.perf_counter() - t0}
    result = replace(result, falsified_classes=np.asarray(fcls, np.int8), description=desc)
    if result.soundness()["falsified_in_safe"]:
        warnings.warn(f"refine: {result.soundness()['falsified_in_safe']} falsified states lie in the 'safe' "
                      "class: the verification is not sound there", RuntimeWarning, stacklevel=2)
    return result


def _falsified_states(falsified, n: int) -> np.ndarray:
    if falsified is None:
        return np.zeros((0, n))
    if hasattr(falsified, "states") and hasattr(falsified, "falsified"):
        s = np.asarray(falsified.states, float)[np.asarray(falsified.falsified, bool)]
    else:
        s = np.asarray(falsified, float)
    if s.size == 0:
        return np.zeros((0, n))
    if s.ndim != 2 or s.shape[1] != n or not np.all(np.isfinite(s)):
        raise ValueError(f"falsified must be finite states of shape (N, {n}) or a Falsification")
    return s


def _convergence(grids, vals, v_c, coarse: Grid, band_cells: int) -> dict:
    """The observed order near the zero level set from the first three grids."""
    if len(grids) < 3:
        return {"order": None, "note": "needs three grids (two refinement factors)"}
    near = _band_mask(v_c, coarse, max(band_cells, 1), np.zeros(coarse.shape)).reshape(-1)
    if not near.any():
        return {"order": None, "note": "the coarse V has no zero level set on the grid (no sign change)"}
    ok = near & np.all(np.isfinite(vals[:3]), axis=0)
    if not ok.any():
        return {"order": None, "note": "no node near the zero level set answered on all three grids"}
    e01 = float(np.mean(np.abs(vals[0, ok] - vals[1, ok])))
    e12 = float(np.mean(np.abs(vals[1, ok] - vals[2, ok])))
    h = [math.hypot(*g.spacing) for g in grids[:3]]
    p = observed_order(h, (e01, e12))
    out = {"order": p, "nodes": int(ok.sum()), "differences": [e01, e12], "cell_diagonals": h,
           "definition": "mean |V_k - V_k+1| over the coarse nodes within the band of the zero level set; "
                         "p solves (h0^p - h1^p) / (h1^p - h2^p) = e01 / e12"}
    if p is None:
        out["note"] = "the differences do not shrink: no convergence observed"
        out["finest_error"] = None
    else:
        r = h[1] / h[2]
        out["finest_error"] = e12 / (r ** p - 1.0)
    return out
