"""State-dependent perception error bounds: |e_i| <= ebar_i(x, t), x the *true* state.

Three kinds, each a frozen dataclass (a JAX pytree, so it can be an argument of compiled
programs) with ``state_dependent = True``:

* ``StateDependentError(fn, lo, hi)``: a JAX function ``fn(x, t) -> (n,)`` (x (n,) in state
  units, t the forward time in s) on the state box [lo, hi] (its *domain*).
* ``GridError(grid, values, times=None)``: values (*grid.shape, n) on a grid, or
  (n_times, *grid.shape, n) at forward times; between nodes the rule is multilinear
  interpolation in x, linear in t between ``times`` and held beyond the first and last.
  Its domain is the grid's box.
* ``RegionError(components, edges, boxes)``: piecewise constant on the axis-aligned cells of
  some state components (``edges[k]`` the interior bin edges of ``components[k]``; the first
  and last bins run to -inf and +inf, so every state has a region); a state on an edge
  belongs to the bin above it (``at``), and sound sups and infs over boxes take every bin a
  closed box touches. Its domain is all of state space.

The interface every consumer uses (B boxes, n components, numpy float64 unless said):

* ``at(x, t) -> (n,)``: ebar at one state (JAX, traceable); 0 outside the domain, so a
  falsifier uses no error where the bound says nothing.
* ``sup_box(lo, hi, t0, t1) -> (B, n)``: a sound upper bound of ebar over the state boxes
  [lo, hi] (B, n) and the times [t0, t1]; ValueError if a box leaves the domain.
* ``inf_box(lo, hi, t0, t1) -> (B, n)``: a sound lower bound (>= 0) over the same.
* ``__call__(t) -> (n,)``: the global box, sup over the whole domain at time t; every
  consumer that treats the bound as one box (``perception.error_bound`` / ``error_sup``)
  therefore gets a box that holds at every state: sound, only looser.
* ``global_inf(t0, t1) -> (n,)``: the inf over the domain and [t0, t1], which
  ``perception.error_inf`` returns: an error inside it is admissible at every state.
* ``domain -> (lo, hi)``, ``n``, ``time_invariant``, ``scaled(s)``, ``describe()``.

Hand-written: no library offers sound interval sups of user functions over boxes in JAX
(``rovercore.interval`` does the enclosure itself).
"""

from __future__ import annotations

import functools
import json
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from .grid import Grid
from .interval import UnsupportedPrimitive, depends_on_time, interval_bounds

__all__ = ["StateDependentError", "GridError", "RegionError", "is_state_dependent", "uncovered_axis",
           "periodic_conflict"]

# box edges within this fraction of a cell of a grid node are read as lying on it (float32 bounds
# carry that much round-off); what a true sliver beyond adds is accounted for in GridError._extreme
_SNAP = 1e-6

# the global sup / inf of a function bound subdivide its domain into at most this many boxes
# (the enclosure of a small box is tighter: the dependency problem shrinks with the width)
_GLOBAL_CELLS = 4096


def uncovered_axis(error, grid: Grid):
    """The first axis on which the bound's domain does not cover the grid's box (up to float
    round-off), as (axis, domain lo, domain hi, grid lo, grid hi), or None when it covers it."""
    dlo, dhi = (np.asarray(v, float) for v in error.domain)
    glo, ghi = np.asarray(grid.lo, float), np.asarray(grid.hi, float)
    tol = 1e-6 * (1.0 + np.maximum(np.abs(glo), np.abs(ghi)))
    bad = np.flatnonzero((dlo > glo + tol) | (dhi < ghi - tol))
    if not bad.size:
        return None
    i = int(bad[0])
    return i, dlo[i], dhi[i], glo[i], ghi[i]


def periodic_conflict(error, grid: Grid):
    """Why ``at`` of a state-dependent bound disagrees with the grid's wrapping, or None.

    The control sets wrap every node neighbourhood into the grid's period on a periodic axis
    before bounding ebar; the falsifiers and the replay call ``at`` at unwrapped states (an
    angle past the seam). The two agree only if ebar beyond the period is what the wrapped
    state reads, or is 0 (admissible everywhere, so a falsifier using it stays sound):

    * a ``RegionError`` must not partition a periodic component (``at`` reads the bins of the
      unwrapped value);
    * a ``GridError`` whose own grid is periodic on the axis must have the same lo and hi
      there (its ``at`` wraps into its own period); otherwise, like any other bound, its
      domain must not reach beyond the grid's period on that axis (``at`` is 0 outside it).

    A bound built on another (a sampled-data bound's ``base``) is checked on that one too.

    Returns a message naming the axis and the fix, or None when they agree.
    """
    base = getattr(error, "base", None)
    if is_state_dependent(base):
        why = periodic_conflict(base, grid)
        if why is not None:
            return why
    for i in grid.periodic_dims:
        g0, g1 = float(grid.lo[i]), float(grid.hi[i])
        tol = 1e-6 * (1.0 + max(abs(g0), abs(g1)))
        if isinstance(error, RegionError):
            if i in error.components:
                return (f"the RegionError partitions state component {i}, which is periodic on the verification "
                        f"grid ([{g0:.6g}, {g1:.6g}]): its at() reads the bin of the unwrapped value (an angle "
                        "past the seam) while the control sets wrap it, so falsifiers and the replay would use "
                        "another region's box; partition only non-periodic components, or give the bound as a "
                        "GridError on a grid periodic on that axis with the same lo and hi")
            continue
        if isinstance(error, GridError) and error.grid.is_periodic(i):
            a0, a1 = float(error.grid.lo[i]), float(error.grid.hi[i])
            if abs(a0 - g0) > tol or abs(a1 - g1) > tol:
                return (f"the GridError's grid is periodic on axis {i} with period [{a0:.6g}, {a1:.6g}], the "
                        f"verification grid's is [{g0:.6g}, {g1:.6g}]: they wrap states differently; give the "
                        "GridError on a grid with the same lo and hi on that axis")
            continue
        dlo, dhi = (np.asarray(v, float) for v in error.domain)
        if dlo[i] < g0 - tol or dhi[i] > g1 + tol:
            return (f"the state-dependent error bound's domain [{dlo[i]:.6g}, {dhi[i]:.6g}] on axis {i} reaches "
                    f"beyond the verification grid's period [{g0:.6g}, {g1:.6g}] (a periodic axis): its at() "
                    "at an unwrapped state there need not equal its value at the wrapped state the control sets "
                    "use; give the bound on exactly the period on that axis (at() is then 0 beyond it)")
    return None


def is_state_dependent(error) -> bool:
    """Whether ``error`` is a state-dependent bound (has ``state_dependent`` True)."""
    return bool(getattr(error, "state_dependent", False))


def _boxes(lo, hi, n: int):
    lo = np.atleast_2d(np.asarray(lo, float))
    hi = np.atleast_2d(np.asarray(hi, float))
    if lo.shape != hi.shape or lo.shape[-1] != n:
        raise ValueError(f"state boxes must be (B, {n}) arrays lo and hi of one shape, got {lo.shape} and {hi.shape}")
    if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
        raise ValueError("state boxes must be finite with lo <= hi")
    return lo, hi


def _times(t0, t1):
    t0, t1 = float(t0), float(t1)
    if not (np.isfinite(t0) and np.isfinite(t1)) or t1 < t0:
        raise ValueError(f"need a finite time interval t0 <= t1, got [{t0}, {t1}]")
    return t0, t1


def _checked(values, what: str) -> np.ndarray:
    v = np.asarray(values, float)
    if not np.all(np.isfinite(v)):
        raise ValueError(f"{what}: the error bound is not finite at {int((~np.isfinite(v)).sum())} entries")
    if np.any(v < 0):
        raise ValueError(f"{what}: the error bound is negative (min {v.min():.4g}); half-widths must be >= 0")
    return v


def _outward32(v, direction: str) -> np.ndarray:
    """float64 -> float32 rounded down or up, so a box cast to float32 never shrinks."""
    v = np.asarray(v, np.float64)
    f = v.astype(np.float32)
    if direction == "down":
        return np.where(f.astype(np.float64) > v, np.nextafter(f, np.float32(-np.inf)), f)
    return np.where(f.astype(np.float64) < v, np.nextafter(f, np.float32(np.inf)), f)


def _domain_cells(lo, hi, cells: int):
    """A regular subdivision of the box [lo, hi] (n,) into at most ``cells`` boxes: (C, n) each."""
    n = len(lo)
    per = max(1, int(np.floor(cells ** (1.0 / n))))
    edges = [np.linspace(a, b, per + 1) for a, b in zip(lo, hi)]
    idx = np.stack(np.meshgrid(*[np.arange(per)] * n, indexing="ij"), -1).reshape(-1, n)
    blo = np.stack([edges[i][idx[:, i]] for i in range(n)], -1)
    bhi = np.stack([edges[i][idx[:, i] + 1] for i in range(n)], -1)
    return blo, bhi


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class StateDependentError:
    """ebar(x, t) = scale * fn(x, t) on the state box [lo, hi] (n,) each (state units).

    ``fn`` is written in JAX for one state (x (n,), t a scalar, forward time in s) with
    primitives that have interval rules (``rovercore.interval``): sups and infs over boxes
    are its interval inclusion over the box and the time interval, sound but not tight.
    ``scale`` is traced (sweeps do not recompile). Checked at construction: the right shape,
    finite and >= 0 at the domain's centre and corners and 256 random states.

    On a periodic axis of a verification grid the domain must be exactly the grid's period
    there (``at`` is 0 beyond it; a wider domain is refused by ``periodic_conflict``: ``at``
    at an unwrapped angle need not equal the wrapped state's value the control sets use).
    """

    fn: Callable = field(metadata=dict(static=True))
    lo: Any = field(metadata=dict(static=True))
    hi: Any = field(metadata=dict(static=True))
    scale: Any = 1.0
    time_invariant: bool = field(default=False, metadata=dict(static=True))
    state_dependent: bool = field(default=True, metadata=dict(static=True))

    def __init__(self, fn: Callable, lo, hi, scale=1.0, time_invariant: bool | None = None,
                 state_dependent: bool = True):
        lo_a, hi_a = (np.atleast_1d(np.asarray(v, float)) for v in (lo, hi))
        if lo_a.ndim != 1 or lo_a.shape != hi_a.shape or not np.all(np.isfinite(lo_a)) or not np.all(
                np.isfinite(hi_a)) or np.any(lo_a > hi_a):
            raise ValueError(f"StateDependentError domain: lo and hi must be finite (n,) vectors with lo <= hi, got "
                             f"{lo_a.tolist()} and {hi_a.tolist()}")
        if not callable(fn):
            raise TypeError("StateDependentError needs fn(x, t) -> (n,) written in JAX")
        object.__setattr__(self, "fn", fn)
        object.__setattr__(self, "lo", tuple(map(float, lo_a)))
        object.__setattr__(self, "hi", tuple(map(float, hi_a)))
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "state_dependent", True)
        n = len(lo_a)
        if time_invariant is None:
            time_invariant = not depends_on_time(fn, n)
        object.__setattr__(self, "time_invariant", bool(time_invariant))
        if not isinstance(scale, jax.core.Tracer):
            self._validate()

    def _validate(self):
        n = self.n
        lo, hi = np.asarray(self.lo), np.asarray(self.hi)
        rng = np.random.default_rng(0)
        corners = np.array(np.meshgrid(*[[0.0, 1.0]] * n, indexing="ij")).reshape(n, -1).T if n <= 10 else \
            np.zeros((0, n))
        pts = np.concatenate([[0.5 * np.ones(n)], corners, rng.uniform(0, 1, (256, n))]) * (hi - lo) + lo
        try:
            out = np.asarray(jax.vmap(lambda x: jnp.asarray(self.fn(x, 0.0)))(jnp.asarray(pts, jnp.float32)))
        except Exception as exc:  # noqa: BLE001 - re-raised with what the function must be
            raise ValueError(f"StateDependentError: fn(x, t) failed on states of its domain: {exc}") from exc
        if out.shape != (len(pts), n):
            raise ValueError(f"StateDependentError: fn(x, t) must return one half-width per state component, shape "
                             f"({n},); it returned shape {out.shape[1:]}")
        _checked(out * float(np.asarray(self.scale)), "StateDependentError on sampled states")

    @property
    def n(self) -> int:
        """The number of state components."""
        return len(self.lo)

    @property
    def domain(self):
        """(lo, hi) (n,) each: the state box the bound is given on."""
        return np.asarray(self.lo), np.asarray(self.hi)

    def at(self, x, t):
        """ebar(x, t) (n,) at one state x (n,) and forward time t (s); 0 outside the domain (JAX)."""
        x = jnp.asarray(x)
        inside = jnp.all((x >= jnp.asarray(self.lo, x.dtype)) & (x <= jnp.asarray(self.hi, x.dtype)))
        v = self.scale * jnp.asarray(self.fn(x, t), x.dtype)
        return jnp.where(inside, jnp.maximum(v, 0.0), 0.0)

    def _enclose(self, lo, hi, t0, t1):
        lo, hi = _boxes(lo, hi, self.n)
        t0, t1 = _times(t0, t1)
        dlo, dhi = self.domain
        tol = 1e-6 * (1.0 + np.maximum(np.abs(dlo), np.abs(dhi)))
        if np.any(lo < dlo - tol) or np.any(hi > dhi + tol):
            raise ValueError(f"a state box leaves the error bound's domain [{dlo.tolist()}, {dhi.tolist()}]: give the "
                             "bound on a domain that covers the grid plus its error margin")
        a = np.concatenate([np.maximum(lo, dlo), np.full((len(lo), 1), t0)], 1)
        b = np.concatenate([np.minimum(hi, dhi), np.full((len(lo), 1), t1)], 1)
        try:
            elo, ehi = _enclosure(self.fn, self.n, jnp.asarray(_outward32(a, "down")), jnp.asarray(_outward32(b, "up")))
        except UnsupportedPrimitive as exc:
            raise ValueError(f"the state-dependent error bound cannot be bounded over state boxes: {exc}. Write it in "
                             "JAX with primitives that have interval rules, or give it as values on a grid "
                             "(GridError)") from exc
        s = float(np.asarray(self.scale))
        return np.asarray(elo, float) * s, np.asarray(ehi, float) * s

    def sup_box(self, lo, hi, t0, t1) -> np.ndarray:
        """A sound upper bound (B, n) of ebar over the boxes [lo, hi] (B, n) and [t0, t1] (s)."""
        _, ehi = self._enclose(lo, hi, t0, t1)
        if not np.all(np.isfinite(ehi)):
            raise ValueError("the state-dependent error bound's enclosure over a box is not finite (a division or a "
                             "log near a singularity?): rewrite fn, or give it as values on a grid (GridError)")
        return np.maximum(ehi, 0.0)

    def inf_box(self, lo, hi, t0, t1) -> np.ndarray:
        """A sound lower bound (B, n), >= 0, of ebar over the boxes [lo, hi] (B, n) and [t0, t1] (s)."""
        elo, _ = self._enclose(lo, hi, t0, t1)
        return np.clip(np.nan_to_num(elo, nan=0.0, neginf=0.0), 0.0, None)

    def _global(self, t0, t1, kind):
        blo, bhi = _domain_cells(*self.domain, _GLOBAL_CELLS)
        if kind == "sup":
            return self.sup_box(blo, bhi, t0, t1).max(0)
        return self.inf_box(blo, bhi, t0, t1).min(0)

    def __call__(self, t):
        """The global box (n,): sup of ebar over the domain at forward time t (s)."""
        return self._global(t, t, "sup")

    def global_sup(self, t0, t1) -> np.ndarray:
        """sup of ebar over the domain and [t0, t1] (n,), sound."""
        return self._global(t0, t1, "sup")

    def global_inf(self, t0, t1) -> np.ndarray:
        """inf of ebar over the domain and [t0, t1] (n,), sound (>= 0)."""
        return self._global(t0, t1, "inf")

    def scaled(self, s) -> "StateDependentError":
        """The bound times the scalar s."""
        return StateDependentError(self.fn, self.lo, self.hi, self.scale * s, self.time_invariant)

    def describe(self) -> dict:
        """Type, function name, domain and scale, as JSON."""
        sc = self.scale
        return {"type": "StateDependentError", "fn": getattr(self.fn, "__qualname__", repr(self.fn)),
                "domain": [list(self.lo), list(self.hi)], "time_invariant": self.time_invariant,
                "scale": "traced" if isinstance(sc, jax.core.Tracer) else float(np.asarray(sc))}


@functools.partial(jax.jit, static_argnums=(0, 1))
def _enclosure(fn, n, a, b):
    """Interval inclusions (lo, hi) (B, n) of fn(z[:n], z[n]) over the boxes [a, b] (B, n + 1)."""
    g = lambda z: jnp.atleast_1d(jnp.asarray(fn(z[:n], z[n]), jnp.float32))
    return jax.vmap(lambda lo, hi: interval_bounds(g, lo, hi))(a, b)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class GridError:
    """ebar given by ``values`` on ``grid``: (*grid.shape, n), or (n_times, *grid.shape, n) at
    the forward times ``times`` (s, increasing). Between nodes: multilinear in x (so the sup
    and inf over a box are the max and min over the nodes of the cells it touches, exactly),
    linear in t between times, held before the first and after the last. A periodic axis of
    the grid wraps (``at`` too). On a periodic axis of a verification grid the bound's grid
    must be periodic with the same lo and hi there, or, non-periodic, not reach beyond the
    period (``periodic_conflict``)."""

    grid: Grid = field(metadata=dict(static=True))
    values: Any
    times: Any = None
    time_invariant: bool = field(default=True, metadata=dict(static=True))
    state_dependent: bool = field(default=True, metadata=dict(static=True))

    def __init__(self, grid: Grid, values, times=None, time_invariant: bool | None = None,
                 state_dependent: bool = True):
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "state_dependent", True)
        if isinstance(values, jax.core.Tracer):
            object.__setattr__(self, "values", values)
            object.__setattr__(self, "times", times)
            object.__setattr__(self, "time_invariant", bool(time_invariant if time_invariant is not None else
                                                            times is None))
            return
        v = np.asarray(values, float)
        shape = tuple(grid.shape)
        if times is None:
            if v.shape[:-1] != shape or v.ndim != len(shape) + 1:
                raise ValueError(f"GridError values must be (*grid.shape, n) = {shape + ('n',)}, got {v.shape}")
            v = v[None]
        else:
            t = np.atleast_1d(np.asarray(times, float))
            if t.ndim != 1 or not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
                raise ValueError(f"GridError times must be finite and strictly increasing, got {t.tolist()}")
            if v.shape[1:-1] != shape or v.shape[0] != len(t) or v.ndim != len(shape) + 2:
                raise ValueError(f"GridError values with {len(t)} times must be (n_times, *grid.shape, n) = "
                                 f"{(len(t),) + shape + ('n',)}, got {v.shape}")
            object.__setattr__(self, "times", jnp.asarray(t, jnp.float32))
        if v.shape[-1] != grid.ndim:
            raise ValueError(f"GridError values give {v.shape[-1]} half-widths per node; the grid's states have "
                             f"{grid.ndim} components")
        _checked(v, "GridError values")
        object.__setattr__(self, "values", jnp.asarray(v, jnp.float32))
        object.__setattr__(self, "time_invariant", times is None or v.shape[0] == 1)

    @property
    def n(self) -> int:
        """The number of state components."""
        return self.grid.ndim

    @property
    def domain(self):
        """(lo, hi) (n,) each: the grid's box."""
        return np.asarray(self.grid.lo, float), np.asarray(self.grid.hi, float)

    def _time_weights(self, t):
        """(k0, k1, w): slices and the weight of k1 at forward time t (JAX)."""
        if self.times is None or self.values.shape[0] == 1:
            return 0, 0, 0.0
        ts = self.times
        k = jnp.clip(jnp.searchsorted(ts, t, side="right") - 1, 0, ts.shape[0] - 2)
        w = jnp.clip((t - ts[k]) / (ts[k + 1] - ts[k]), 0.0, 1.0)
        return k, k + 1, w

    def at(self, x, t):
        """ebar(x, t) (n,) by the interpolation rule; 0 outside the grid's box (JAX)."""
        x = jnp.asarray(x)
        lo, hi = (jnp.asarray(v, x.dtype) for v in self.domain)
        per = jnp.asarray([self.grid.is_periodic(i) for i in range(self.n)])
        inside = jnp.all(per | ((x >= lo) & (x <= hi)))
        k0, k1, w = self._time_weights(t)
        out = []
        for j in range(self.n):
            a = self.grid.interpolate(self.values[k0][..., j], x, out_of_bounds="nan")
            b = self.grid.interpolate(self.values[k1][..., j], x, out_of_bounds="nan")
            out.append((1.0 - w) * a + w * b)
        v = jnp.nan_to_num(jnp.stack(out).astype(x.dtype), nan=0.0)  # NaN only outside, masked below
        return jnp.where(inside, jnp.maximum(v, 0.0), 0.0)

    def _node_ranges(self, lo, hi, outward: bool = False):
        """Per axis, the first and last node index (B,) of the cells the boxes touch: box edges
        within ``_SNAP`` of a cell of a node taken to lie on it, or (``outward``) every node
        such an edge could reach, cut to the grid."""
        g = self.grid
        firsts, lasts = [], []
        for i, (a0, dx, N) in enumerate(zip(g.lo, g.spacing, g.shape)):
            r_lo = (lo[:, i] - a0) / dx
            r_hi = (hi[:, i] - a0) / dx
            if outward:
                j0 = np.floor(r_lo - _SNAP).astype(np.int64)
                j1 = np.ceil(r_hi + _SNAP).astype(np.int64)
                if not g.is_periodic(i):
                    j0, j1 = np.clip(j0, 0, N - 1), np.clip(j1, 0, N - 1)
                firsts.append(j0)
                lasts.append(np.maximum(j1, j0))
                continue
            j0 = np.floor(r_lo + _SNAP).astype(np.int64)
            j1 = np.maximum(np.ceil(r_hi - _SNAP).astype(np.int64), j0)
            if not g.is_periodic(i) and (j0.min() < 0 or j1.max() > N - 1):
                raise ValueError(f"a state box leaves the GridError's grid on axis {i} ([{a0:.6g}, "
                                 f"{a0 + (N - 1) * dx:.6g}]): give the bound on a grid that covers the verification "
                                 "grid plus its error margin")
            firsts.append(j0)
            lasts.append(j1)
        return firsts, lasts

    def _time_slices(self, t0, t1):
        if self.times is None or self.values.shape[0] == 1:
            return [0]
        ts = np.asarray(self.times, float)
        k0 = max(int(np.searchsorted(ts, t0, side="right")) - 1, 0)
        k1 = min(int(np.searchsorted(ts, t1, side="left")), len(ts) - 1)
        return list(range(k0, max(k1, k0) + 1))

    def node_sup(self, t0, t1) -> np.ndarray:
        """The sup over [t0, t1] (s) of ebar at every node of the bound's grid (*grid.shape, n):
        the max of the time slices from the one before t0 to the one after t1 (linear in t)."""
        vals = np.asarray(self.values, float)[self._time_slices(*_times(t0, t1))]
        return vals.max(0)

    def _extreme(self, lo, hi, t0, t1, kind):
        lo, hi = _boxes(lo, hi, self.n)
        t0, t1 = _times(t0, t1)
        snapped = self._window_extreme(lo, hi, t0, t1, kind, self._node_ranges(lo, hi))
        # an edge snapped onto a node may in truth enter the next cell by up to _SNAP of it; there
        # the multilinear weights of the nodes beyond sum to at most n _SNAP, so the value moves
        # from the snapped window's extreme towards the wider window's by at most that fraction
        wider = self._window_extreme(lo, hi, t0, t1, kind, self._node_ranges(lo, hi, outward=True))
        return snapped + self.n * _SNAP * (wider - snapped)

    def _window_extreme(self, lo, hi, t0, t1, kind, ranges):
        firsts, lasts = ranges
        # linear in t: the extremes over [t0, t1] are at the time nodes inside it or at its ends,
        # which lie between two neighbouring slices; taking every slice from the one before t0 to
        # the one after t1 covers them (max/min of convex combinations)
        vals = np.asarray(self.values, float)[self._time_slices(t0, t1)]
        red = np.max if kind == "sup" else np.min
        vals = red(vals, axis=0)  # (*shape, n)
        out = np.empty((len(lo), self.n))
        spans = [int((b - a).max()) + 1 for a, b in zip(firsts, lasts)]
        # every box touches at most spans[i] nodes per axis: gather the block and reduce (vectorised
        # over boxes; a shorter window is padded with its own last index, which changes no extreme)
        idx_axes = []
        for i, (a, b, s) in enumerate(zip(firsts, lasts, spans)):
            offs = np.minimum(a[:, None] + np.arange(s)[None], b[:, None])
            if self.grid.is_periodic(i):
                offs = np.mod(offs, self.grid.shape[i])
            idx_axes.append(offs)
        grids = np.meshgrid(*[np.arange(s) for s in spans], indexing="ij")
        flat = [g.reshape(-1) for g in grids]
        picks = tuple(ax[:, f] for ax, f in zip(idx_axes, flat))  # each (B, prod(spans))
        gathered = vals[picks]  # (B, prod(spans), n)
        out[:] = red(gathered, axis=1)
        return out

    def sup_box(self, lo, hi, t0, t1) -> np.ndarray:
        """max of ebar over the boxes [lo, hi] (B, n) and [t0, t1] (s): exact under the rule (up to
        n 1e-6 of the value's change into a cell an edge enters by a 1e-6 sliver, added outward)."""
        return self._extreme(lo, hi, t0, t1, "sup")

    def inf_box(self, lo, hi, t0, t1) -> np.ndarray:
        """min of ebar over the boxes [lo, hi] (B, n) and [t0, t1] (s): exact under the rule (up to
        the same sliver as ``sup_box``, taken outward)."""
        return self._extreme(lo, hi, t0, t1, "inf")

    def __call__(self, t):
        """The global box (n,): max over the grid at forward time t (s)."""
        return self.global_sup(t, t)

    def global_sup(self, t0, t1) -> np.ndarray:
        """max of ebar over the grid and [t0, t1] (n,)."""
        vals = np.asarray(self.values, float)[self._time_slices(*_times(t0, t1))]
        return vals.reshape(-1, self.n).max(0)

    def global_inf(self, t0, t1) -> np.ndarray:
        """min of ebar over the grid and [t0, t1] (n,)."""
        vals = np.asarray(self.values, float)[self._time_slices(*_times(t0, t1))]
        return vals.reshape(-1, self.n).min(0)

    def scaled(self, s) -> "GridError":
        """The bound times the scalar s."""
        v = self.values * s
        if self.times is None:
            v = v[0]
        return GridError(self.grid, v, self.times)

    def describe(self) -> dict:
        """Type, grid, value range and times, as JSON."""
        v = self.values
        rng = None if isinstance(v, jax.core.Tracer) else [np.asarray(v).reshape(-1, self.n).min(0).tolist(),
                                                            np.asarray(v).reshape(-1, self.n).max(0).tolist()]
        return {"type": "GridError", "grid": self.grid.describe(), "value_range": rng,
                "rule": "multilinear in x between nodes, linear in t between times",
                "times": None if self.times is None else np.asarray(self.times).tolist()}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class RegionError:
    """ebar piecewise constant on the cells of a partition of some state components.

    ``components`` (k,) the state indices the partition splits; ``edges`` k increasing
    arrays of interior edges (the first and last bins are unbounded); ``boxes`` of shape
    (len(edges[0]) + 1, ..., len(edges[k-1]) + 1, n): the half-widths in each region.
    ``guarantees`` optional JSON text per region (from ``ErrorSamples.calibrated``).
    Time-invariant. ``at`` does not wrap angles, so the partition must not split a component
    that is periodic on the verification grid (refused by ``periodic_conflict``; use a
    ``GridError`` on a grid periodic on that axis instead).
    """

    components: tuple = field(metadata=dict(static=True))
    edges: tuple = field(metadata=dict(static=True))
    boxes: Any
    guarantee: str = field(default="", metadata=dict(static=True))
    n_state: int = field(default=0, metadata=dict(static=True))
    time_invariant: bool = field(default=True, metadata=dict(static=True))
    state_dependent: bool = field(default=True, metadata=dict(static=True))

    def __init__(self, components: Sequence[int], edges: Sequence, boxes, guarantee: str = "", n_state: int = 0,
                 time_invariant: bool = True, state_dependent: bool = True):
        comps = tuple(int(c) for c in np.atleast_1d(components))
        eds = tuple(tuple(map(float, np.atleast_1d(np.asarray(e, float)))) for e in edges)
        if len(comps) != len(eds) or len(set(comps)) != len(comps):
            raise ValueError(f"RegionError: one edge list per distinct component, got components {comps} and "
                             f"{len(eds)} edge lists")
        for c, e in zip(comps, eds):
            if not np.all(np.isfinite(e)) or np.any(np.diff(e) <= 0):
                raise ValueError(f"RegionError: the edges of component {c} must be finite and increasing, got {e}")
        object.__setattr__(self, "components", comps)
        object.__setattr__(self, "edges", eds)
        object.__setattr__(self, "guarantee", guarantee)
        object.__setattr__(self, "time_invariant", True)
        object.__setattr__(self, "state_dependent", True)
        if isinstance(boxes, jax.core.Tracer):
            object.__setattr__(self, "boxes", boxes)
            object.__setattr__(self, "n_state", n_state)
            return
        b = np.asarray(boxes, float)
        want = tuple(len(e) + 1 for e in eds)
        if b.shape[:-1] != want or b.ndim != len(want) + 1:
            raise ValueError(f"RegionError boxes must be {want + ('n',)} (one box per region), got {b.shape}")
        if any(c < 0 or c >= b.shape[-1] for c in comps):
            raise ValueError(f"RegionError: components {comps} must index the {b.shape[-1]} state components")
        _checked(b, "RegionError boxes")
        object.__setattr__(self, "boxes", jnp.asarray(b, jnp.float32))
        object.__setattr__(self, "n_state", int(b.shape[-1]))

    @property
    def n(self) -> int:
        """The number of state components."""
        return self.n_state

    @property
    def domain(self):
        """(lo, hi): all of state space (every state has a region)."""
        return np.full(self.n, -np.inf), np.full(self.n, np.inf)

    def region_of(self, x):
        """The region index tuple of states x (..., n) (numpy; a state on an edge: the bin above)."""
        x = np.asarray(x, float)
        return tuple(np.searchsorted(np.asarray(e), x[..., c], side="right") for c, e in zip(self.components,
                                                                                               self.edges))

    def at(self, x, t):
        """ebar at one state x (n,) (JAX): its region's box."""
        x = jnp.asarray(x)
        idx = tuple(jnp.searchsorted(jnp.asarray(e, x.dtype), x[c], side="right") for c, e in
                    zip(self.components, self.edges))
        return jnp.asarray(self.boxes[idx], x.dtype)

    def _extreme(self, lo, hi, kind):
        lo = np.atleast_2d(np.asarray(lo, float))
        hi = np.atleast_2d(np.asarray(hi, float))
        if lo.shape != hi.shape or lo.shape[-1] != self.n or np.any(lo > hi) or np.isnan(lo).any() or np.isnan(
                hi).any():
            raise ValueError(f"state boxes must be (B, {self.n}) arrays with lo <= hi")
        b = np.asarray(self.boxes, float)
        # closed boxes: every bin the box touches, an edge point counting for both of its bins
        first = [np.searchsorted(np.asarray(e), lo[:, c], side="left") for c, e in zip(self.components, self.edges)]
        last = [np.searchsorted(np.asarray(e), hi[:, c], side="right") for c, e in zip(self.components, self.edges)]
        red = np.max if kind == "sup" else np.min
        out = np.empty((len(lo), self.n))
        spans = [int((l1 - f).max()) + 1 for f, l1 in zip(first, last)]
        grids = np.meshgrid(*[np.arange(s) for s in spans], indexing="ij")
        picks = tuple(np.minimum(f[:, None] + g.reshape(-1)[None], l1[:, None]) for f, l1, g in
                      zip(first, last, grids))
        out[:] = red(b[picks], axis=1)
        return out

    def sup_box(self, lo, hi, t0=0.0, t1=0.0) -> np.ndarray:
        """max of the boxes of the regions the state boxes [lo, hi] (B, n) touch (B, n)."""
        return self._extreme(lo, hi, "sup")

    def inf_box(self, lo, hi, t0=0.0, t1=0.0) -> np.ndarray:
        """min of the boxes of the regions the state boxes [lo, hi] (B, n) touch (B, n)."""
        return self._extreme(lo, hi, "inf")

    def __call__(self, t):
        """The global box (n,): max over the regions."""
        return np.asarray(self.boxes, float).reshape(-1, self.n).max(0)

    def global_sup(self, t0, t1) -> np.ndarray:
        """max over the regions (n,)."""
        return self(t0)

    def global_inf(self, t0, t1) -> np.ndarray:
        """min over the regions (n,)."""
        return np.asarray(self.boxes, float).reshape(-1, self.n).min(0)

    def scaled(self, s) -> "RegionError":
        """The boxes times the scalar s (without the guarantee: a scaled box has another coverage)."""
        return RegionError(self.components, self.edges, self.boxes * s, n_state=self.n)

    def describe(self) -> dict:
        """Type, partition, boxes (and the per-region guarantees, if any), as JSON."""
        b = self.boxes
        out = {"type": "RegionError", "components": list(self.components), "edges": [list(e) for e in self.edges],
               "boxes": "traced" if isinstance(b, jax.core.Tracer) else np.asarray(b).tolist(),
               "rule": "piecewise constant; a state on an edge belongs to the bin above it, sups over boxes take "
                       "every bin a closed box touches"}
        if self.guarantee:
            out["guarantee"] = json.loads(self.guarantee)
        return out
