"""Perception error bounds: |e_i| <= ebar_i(t) componentwise, t the forward time (s).

* ``BoxError(bound)``: a constant box (0 = that component is perceived exactly).
* ``GrowingBoxError(rate, start=0.0)``: ebar(t) = rate * max(t - start, 0), t the
  time since the error was last reset (e.g. dead reckoning since the last position fix).
* any callable ``bound(t) -> (n,)`` (written in JAX if it is to be traced).
* ``ErrorSamples(errors, states=None)``: observed errors (N, n), optionally with the true states
  (N, n); ``bound(coverage)`` gives a box, ``calibrated(alpha, delta)`` a box with a
  finite-sample guarantee, and with ``regions`` a ``state_error.RegionError`` calibrated per
  region of the true states.
* a state-dependent bound ebar(x, t) (``rovercore.state_error``): taken as it is. Where a
  consumer needs one box, ``error_bound`` / ``error_sup`` give its sup over the bound's whole
  domain and ``error_inf`` its inf there (sound both ways, only loose); control sets and
  falsifiers use the bound state by state.

Every bound is evaluated with ``error_bound(error, t)`` and is validated: finite and
non-negative.

Over a time interval [t0, t1], ``error_sup`` gives a sound upper bound of
sup_t ebar(t) and ``error_inf`` a sound lower bound of inf_t ebar(t) (componentwise):
exact for ``BoxError`` and ``GrowingBoxError`` (constant, and nondecreasing in t); for a
callable, the interval inclusion of the callable over [t0, t1] (``rovercore.interval``), so
a callable must be written in JAX with primitives that have interval rules (a clear
error names the one that has none). Control sets between two sample times use the sup
(the box must cover every instant of the interval); piecewise-constant error signals of
the falsifiers use the inf (a piece must be admissible at every instant it is held).
"""

from __future__ import annotations

import csv
import json
import math
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from scipy import stats

from .interval import UnsupportedPrimitive, interval_bounds
from .state_error import RegionError

__all__ = ["BoxError", "GrowingBoxError", "ErrorSamples", "error_bound", "error_sup", "error_inf", "as_error",
           "describe_error"]


def _vector(v, name: str) -> np.ndarray:
    a = np.atleast_1d(np.asarray(v, dtype=float))
    if a.ndim != 1:
        raise ValueError(f"{name} must be a vector (one entry per state component), got shape {a.shape}")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"{name} must be finite, got {a.tolist()}")
    if np.any(a < 0):
        raise ValueError(f"{name} must be >= 0 (a half-width), got {a.tolist()}")
    return a


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class BoxError:
    """|e_i| <= bound_i for all t. ``bound`` (n,) in state units (m, rad, ...)."""

    bound: Any
    # JSON text of the statistical guarantee the box was calibrated with (``ErrorSamples.calibrated``),
    # empty for a box given as it is; static: it describes the numbers, it is not one
    guarantee: str = field(default="", metadata=dict(static=True))

    def __post_init__(self):
        if isinstance(self.bound, (list, tuple, float, int, np.ndarray)):
            object.__setattr__(self, "bound", jnp.asarray(_vector(self.bound, "BoxError bound"), jnp.float32))

    def __call__(self, t):
        """ebar(t) (n,): the bound, at every forward time t (s)."""
        return self.bound

    @property
    def time_invariant(self) -> bool:
        """True: the box does not depend on t."""
        return True

    def scaled(self, s) -> "BoxError":
        """The box times the scalar s (without the guarantee: a scaled box has another coverage)."""
        return BoxError(jnp.asarray(self.bound) * s)

    def describe(self) -> dict:
        """Type and bound (and the calibration guarantee, if any), as JSON."""
        out = {"type": "BoxError", "bound": np.asarray(self.bound).tolist()}
        if self.guarantee:
            out["guarantee"] = json.loads(self.guarantee)
        return out


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class GrowingBoxError:
    """ebar(t) = rate * max(t - start, 0): rate (n,) in units per s, start in s."""

    rate: Any
    start: Any = 0.0

    def __post_init__(self):
        if isinstance(self.rate, (list, tuple, float, int, np.ndarray)):
            object.__setattr__(self, "rate", jnp.asarray(_vector(self.rate, "GrowingBoxError rate"), jnp.float32))
        if isinstance(self.start, (float, int)) and not np.isfinite(self.start):
            raise ValueError(f"GrowingBoxError start must be finite, got {self.start}")

    def __call__(self, t):
        """ebar(t) (n,) at forward time t (s), in state units."""
        return self.rate * jnp.maximum(t - self.start, 0.0)

    @property
    def time_invariant(self) -> bool:
        """False: the box grows with t."""
        return False

    def scaled(self, s) -> "GrowingBoxError":
        """The rate times the scalar s (same start)."""
        return GrowingBoxError(jnp.asarray(self.rate) * s, self.start)

    def describe(self) -> dict:
        """Type, rate and start, as JSON."""
        return {"type": "GrowingBoxError", "rate": np.asarray(self.rate).tolist(),
                "start": float(np.asarray(self.start))}


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class CallableError:
    """Wraps a user's ``bound(t) -> (n,)`` (a pytree with the function static, so it can be
    an argument of compiled programs like the other bounds). ``scale`` multiplies it and
    is traced (``max_safe_scale`` sweeps it without recompiling)."""

    fn: Callable = field(metadata=dict(static=True))
    scale: Any = 1.0

    def __call__(self, t):
        return self.scale * jnp.asarray(self.fn(t))

    @property
    def time_invariant(self) -> bool:
        return False

    def scaled(self, s):
        return CallableError(self.fn, self.scale * s)

    def describe(self) -> dict:
        return {"type": "callable", "fn": getattr(self.fn, "__qualname__", repr(self.fn)),
                "scale": float(np.asarray(self.scale)) if not isinstance(self.scale, jax.core.Tracer) else "traced"}


def as_error(error):
    """Normalise a user's error specification to a bound object with ``__call__(t) -> (n,)``
    (t in s): a BoxError, GrowingBoxError or CallableError as it is, a callable wrapped in a
    CallableError, anything else (an (n,) array of half-widths) as a BoxError."""
    if isinstance(error, (BoxError, GrowingBoxError, CallableError)):
        return error
    if getattr(error, "state_dependent", False):
        return error  # rovercore.state_error: a bound of the true state as well as t
    if isinstance(error, ErrorSamples):
        raise TypeError("ErrorSamples are data, not a bound: use samples.bound(coverage) to get a BoxError")
    if callable(error):
        return CallableError(error)
    return BoxError(error)


def error_bound(error, t, n: int | None = None) -> np.ndarray:
    """Concrete ebar(t) (n,) float64 at forward time t (s), in state units, validated (finite,
    >= 0, and of length ``n`` when given)."""
    e = as_error(error)
    return _validated(e(t), n, f"at t={t}")


def _validated(b, n: int | None, when: str) -> np.ndarray:
    b = np.atleast_1d(np.asarray(b, dtype=float))
    if n is not None and b.shape != (n,):
        raise ValueError(f"the error bound {when} has shape {b.shape}; the state has {n} components, "
                         f"so give one half-width per component (0 where the state is perceived exactly)")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"the error bound {when} is not finite: {b.tolist()}")
    if np.any(b < 0):
        raise ValueError(f"the error bound {when} is negative: {b.tolist()}; half-widths must be >= 0")
    return b


def _interval_check(t0, t1) -> tuple[float, float]:
    t0, t1 = float(t0), float(t1)
    if not (np.isfinite(t0) and np.isfinite(t1)) or t1 < t0:
        raise ValueError(f"need a finite time interval t0 <= t1, got [{t0}, {t1}]")
    return t0, t1


@jax.jit
def _enclosures(err, a, b):
    """Interval inclusions (lo, hi), each (K, n), of a bound over the time intervals [a_k, b_k]
    (a, b (K, 1)); one compiled program per callable (its function is static)."""
    fn = lambda tt: jnp.atleast_1d(jnp.asarray(err(tt[0]), jnp.float32))
    return jax.vmap(lambda lo, hi: interval_bounds(fn, lo, hi))(a, b)


def _callable_enclosure(err, t0: float, t1: float, n: int | None):
    """Interval inclusion (lo, hi) of a callable bound over t in [t0, t1], each (n,)."""
    # 32 sub-intervals: the enclosure of each is tighter (the dependency problem shrinks
    # with the width), and the max / min over them still covers every t in [t0, t1]
    edges = np.linspace(t0, t1, 33)
    try:
        lo, hi = _enclosures(err, jnp.asarray(edges[:-1, None], jnp.float32), jnp.asarray(edges[1:, None], jnp.float32))
    except UnsupportedPrimitive as exc:
        raise ValueError(f"the callable error bound cannot be bounded over the time interval [{t0}, {t1}] s: {exc}. "
                         "Write it in JAX with primitives that have interval rules, or give a BoxError / "
                         "GrowingBoxError") from exc
    lo, hi = np.asarray(lo, float).min(0), np.asarray(hi, float).max(0)
    if n is not None and lo.shape != (n,):
        raise ValueError(f"the error bound has shape {lo.shape}; the state has {n} components")
    return lo, hi


def error_sup(error, t0, t1, n: int | None = None) -> np.ndarray:
    """A sound upper bound (n,) of sup over t in [t0, t1] (s) of ebar(t), componentwise, in
    state units (exact for BoxError and GrowingBoxError; the interval inclusion of a callable)."""
    t0, t1 = _interval_check(t0, t1)
    e = as_error(error)
    if getattr(e, "state_dependent", False):
        # the sup over the bound's whole domain: a box that holds at every state
        return _validated(e.global_sup(t0, t1), n, f"over [{t0}, {t1}]")
    end = error_bound(e, t1, n)  # validates shape, finiteness and sign
    if isinstance(e, BoxError) or isinstance(e, GrowingBoxError):
        return end  # constant or nondecreasing in t
    if t1 == t0:
        return end
    _, hi = _callable_enclosure(e, t0, t1, n)
    # the enclosure's upper end is >= every sample, the endpoints included
    return np.maximum(np.maximum(hi, end), error_bound(e, t0, n))


def error_inf(error, t0, t1, n: int | None = None) -> np.ndarray:
    """A sound lower bound (n,) of inf over t in [t0, t1] (s) of ebar(t), componentwise, in
    state units, >= 0: an error held over [t0, t1] inside this box is admissible at every
    instant of it."""
    t0, t1 = _interval_check(t0, t1)
    e = as_error(error)
    if getattr(e, "state_dependent", False):
        # the inf over the bound's whole domain: an error inside it is admissible at every state
        return np.clip(_validated(e.global_inf(t0, t1), n, f"over [{t0}, {t1}]"), 0.0, None)
    start = error_bound(e, t0, n)
    if isinstance(e, BoxError) or isinstance(e, GrowingBoxError):
        return start  # constant or nondecreasing in t
    if t1 == t0:
        return start
    lo, _ = _callable_enclosure(e, t0, t1, n)
    return np.clip(np.minimum(np.minimum(lo, start), error_bound(e, t1, n)), 0.0, None)


def describe_error(error) -> dict:
    """The bound as JSON for reports: its type and parameters (lists), e.g.
    ``{"type": "BoxError", "bound": [...]}``."""
    return as_error(error).describe()


@dataclass(frozen=True)
class ErrorSamples:
    """Observed perception errors e = x_hat - x, shape (N, n), optionally with the true states.

    ``bound(coverage)`` is the *componentwise* coverage quantile of |e|: for each
    component i the smallest b_i with P(|e_i| <= b_i) >= coverage (the empirical
    quantile with the inverted-CDF definition, so that at least that fraction of the
    samples lie inside, per component). ``bound(coverage, joint=True)`` is the *joint* definition:
    the smallest scaling s of a reference box r (the componentwise maxima of |e|) such
    that at least ``coverage`` of the samples satisfy |e_i| <= s r_i for all i at once.
    Both describe these samples only; ``calibrated(alpha, delta)`` gives a box with a
    finite-sample guarantee about the next error (split conformal or PAC), and with
    ``regions`` a state-dependent bound calibrated region by region of the true states.

    Attributes:
        errors: (N, n) errors in state units (m, rad, ...).
        names: optional names of the n error components.
        states: None, or (N, n) the true state x at which each error was observed (the same
            components and units as the verification's state: a state-dependent bound
            ebar(x) is a function of it).
        state_names: optional names of the n state components.
    """

    errors: np.ndarray
    names: tuple[str, ...] = field(default=())
    states: np.ndarray | None = None
    state_names: tuple[str, ...] = field(default=())

    def __post_init__(self):
        e = np.asarray(self.errors, dtype=float)
        if e.ndim == 1:
            e = e[:, None]
        if e.ndim != 2 or e.shape[0] == 0:
            raise ValueError(f"errors must be an (N, n) array with N >= 1, got shape {e.shape}")
        if not np.all(np.isfinite(e)):
            rows = np.where(~np.all(np.isfinite(e), axis=1))[0]
            raise ValueError(f"errors contain non-finite values in rows {rows[:10].tolist()}; remove or fix them")
        object.__setattr__(self, "errors", e)
        if self.states is not None:
            x = np.asarray(self.states, dtype=float)
            if x.ndim == 1:
                x = x[:, None]
            if x.shape != e.shape:
                raise ValueError(f"states must be (N, n) = {e.shape}, one true state per error with as many "
                                 f"components as the error (the verification's state), got shape {x.shape}")
            if not np.all(np.isfinite(x)):
                rows = np.where(~np.all(np.isfinite(x), axis=1))[0]
                raise ValueError(f"states contain non-finite values in rows {rows[:10].tolist()}; remove or fix them")
            object.__setattr__(self, "states", x)
        elif self.state_names:
            raise ValueError("state_names given without states: pass the true states (N, n) as well")
        if self.state_names and len(self.state_names) != e.shape[1]:
            raise ValueError(f"state_names must name the {e.shape[1]} state components, got {list(self.state_names)}")
        object.__setattr__(self, "names", tuple(self.names))
        object.__setattr__(self, "state_names", tuple(self.state_names))

    @property
    def n(self) -> int:
        """The number of state components."""
        return self.errors.shape[1]

    @classmethod
    def from_csv(cls, path, columns: Sequence[str], scale: Sequence[float] | None = None,
                 state_columns: Sequence[str] | None = None,
                 state_scale: Sequence[float] | None = None) -> "ErrorSamples":
        """Read the named error columns of a CSV file (optionally multiplied by ``scale``, e.g.
        deg -> rad), and with ``state_columns`` (as many as ``columns``, in the same state order)
        the true states, multiplied by ``state_scale`` when given."""
        state_columns = list(state_columns or [])
        if state_columns and len(state_columns) != len(columns):
            raise ValueError(f"state_columns must name one true-state column per error column ({len(columns)}), got "
                             f"{state_columns}")
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in list(columns) + state_columns if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: no column(s) {missing}; the file has {reader.fieldnames}")
            rows = []
            for k, row in enumerate(reader):
                try:
                    rows.append([float(row[c]) for c in list(columns) + state_columns])
                except ValueError as exc:
                    raise ValueError(f"{path}, data row {k + 1}: {exc}") from exc
        data = np.asarray(rows, dtype=float).reshape(-1, len(columns) + len(state_columns))
        e = data[:, :len(columns)]
        if scale is not None:
            e = e * np.asarray(scale, dtype=float)
        if not state_columns:
            return cls(e, tuple(columns))
        x = data[:, len(columns):]
        if state_scale is not None:
            x = x * np.asarray(state_scale, dtype=float)
        return cls(e, tuple(columns), states=x, state_names=tuple(state_columns))

    def _check_coverage(self, coverage: float) -> float:
        c = float(coverage)
        if not (0.0 < c <= 1.0) or not np.isfinite(c):
            raise ValueError(f"coverage must be in (0, 1], got {coverage}")
        return c

    def calibrated(self, alpha: float, delta: float | None = None, *, joint: bool = False,
                   reference=None, regions=None, fallback: str = "global"):
        """A box with a finite-sample guarantee, as a BoxError whose ``guarantee`` says which;
        with ``regions``, a state-dependent bound (``state_error.RegionError``) calibrated region
        by region.

        The samples are assumed exchangeable (e.g. i.i.d.) draws from the error distribution
        the guarantee is about; it says nothing about conditions the data did not cover.

        * ``delta`` None, split conformal: a new error drawn from the same distribution lies
          in the box with probability >= 1 - alpha (marginal over the calibration set too).
          The threshold is the ceil((N + 1)(1 - alpha))-th smallest score.
        * ``delta`` given, PAC (training-conditional): with probability >= 1 - delta over the
          calibration set, the box's coverage is >= 1 - alpha. The threshold is the k-th
          smallest score with k the smallest such that P(Binomial(N, 1 - alpha) <= k - 1)
          >= 1 - delta.

        ``joint=False``: the score of component i is |e_i|, each component gets its own
        threshold, and the guarantee holds per component (the box as a whole: coverage
        >= 1 - n alpha by the union bound; ask for ``joint=True`` for the box itself).
        ``joint=True``: the score is max_i |e_i| / r_i for a reference box r (n,) given as
        ``reference`` and fixed before looking at these samples (default: ones, i.e. a cube),
        and the guarantee holds for the whole box s r at once.

        ``regions``: a partition of the true states (needs ``states``), given as
        ``(components, edges)`` or ``{"components": ..., "edges": ...}`` with ``edges[k]`` the
        increasing interior edges of state component ``components[k]`` (the outer bins are
        unbounded; a state on an edge belongs to the bin above it, as in ``RegionError``). Each
        region is calibrated on its own samples with the same alpha, delta, joint and reference,
        so its guarantee is *conditional on the true state lying in that region* (split
        conformal per region is Mondrian conformal prediction; PAC per region holds given the
        region's sample count, each region with probability >= 1 - delta, all R regions at once
        with probability >= 1 - R delta by the union bound). A region with too few samples for
        the rank (none, or fewer than the threshold needs) gets, with ``fallback="global"``, the
        box calibrated on all samples at the same alpha and delta, recorded as such (its
        guarantee is the global, marginal one, not conditional on the region), and with
        ``fallback="error"`` a ValueError. The ``guarantee`` JSON lists every region: its state
        bounds, n, rank, box, source and statement.

        ValueError when N is too small for the asked alpha (and delta): the threshold would be
        beyond the largest sample, so no finite box has the guarantee.
        """
        a = float(alpha)
        if not (0.0 < a < 1.0):
            raise ValueError(f"alpha must be in (0, 1), got {alpha}")
        if delta is not None and not (0.0 < float(delta) < 1.0):
            raise ValueError(f"delta must be in (0, 1) (or None for split conformal), got {delta}")
        r = None
        if joint:
            r = np.ones(self.n) if reference is None else _vector(reference, "reference")
            if r.shape != (self.n,) or np.any(r <= 0):
                raise ValueError(f"reference must be {self.n} positive half-widths, got {np.asarray(reference)}")
        if regions is not None:
            return self._calibrated_regions(a, delta, r, regions, fallback)
        half, k = _calibrate(np.abs(self.errors), a, delta, r)
        guarantee = _guarantee_json(a, delta, r, self.n, len(self.errors), k)
        return BoxError(_up32(half), guarantee=json.dumps(guarantee, sort_keys=True))

    def _calibrated_regions(self, a: float, delta, r, regions, fallback: str):
        """``calibrated`` with a partition of the states: a RegionError (see ``calibrated``)."""
        if fallback not in ("global", "error"):
            raise ValueError(f"fallback must be 'global' or 'error', got {fallback!r}")
        if self.states is None:
            raise ValueError("calibration per region needs the true states: ErrorSamples(errors, states=...) or "
                             "from_csv(..., state_columns=...)")
        comps, edges = _partition(regions, self.n)
        probe = RegionError(comps, edges, np.zeros(tuple(len(e) + 1 for e in edges) + (self.n,)))
        idx = np.stack(probe.region_of(self.states), axis=-1)  # (N, k) bin per sample
        scores = np.abs(self.errors)
        N = len(scores)
        global_box = None
        try:
            half, k = _calibrate(scores, a, delta, r)
            global_box = _up32(half)
            global_g = _guarantee_json(a, delta, r, self.n, N, k)
        except ValueError as exc:
            global_g = {"refused": str(exc)}
        shape = tuple(len(e) + 1 for e in edges)
        boxes = np.zeros(shape + (self.n,), np.float32)
        names = self.state_names or tuple(f"x{c}" for c in range(self.n))
        listing = []
        for cell in np.ndindex(*shape):
            inside = np.all(idx == np.asarray(cell), axis=1)
            n_r = int(inside.sum())
            bounds = {names[c]: [-math.inf if j == 0 else e[j - 1], math.inf if j == len(e) else e[j]]
                      for c, e, j in zip(comps, edges, cell)}
            entry = {"index": list(cell), "state_bounds": {k_: [_json_float(v) for v in b]
                                                          for k_, b in bounds.items()},
                     "n_samples": n_r}
            try:
                half, k = _calibrate(scores[inside], a, delta, r)
            except ValueError as exc:
                where = " and ".join(f"{lo_} <= {nm} < {hi_}" for nm, (lo_, hi_) in bounds.items())
                if fallback == "error":
                    raise ValueError(f"region {list(cell)} ({where}) has {n_r} samples: {exc}. Collect more errors "
                                     "there, merge regions (fewer edges), or pass fallback='global'") from exc
                if global_box is None:
                    raise ValueError(f"region {list(cell)} ({where}) has {n_r} samples, too few, and the global "
                                     f"fallback is refused too: {global_g['refused']}") from exc
                boxes[cell] = global_box
                entry.update({"source": "global fallback", "rank": None, "box": global_box.tolist(),
                              "statement": ("Too few samples in this region for the rank: its box is the box "
                                            "calibrated on all samples at the same alpha and delta, whose guarantee "
                                            "is the global (marginal over all states) one below, not conditional on "
                                            "this region.")})
            else:
                boxes[cell] = _up32(half)
                entry.update({"source": "region", "rank": int(k), "box": boxes[cell].tolist(),
                              "statement": _statement(a, delta, r is not None, self.n, region=True)})
            listing.append(entry)
        guarantee = {
            "method": ("split conformal" if delta is None else "PAC (binomial tail)") + " per region",
            "alpha": a, "delta": None if delta is None else float(delta), "n_samples": int(N),
            "box": "joint (scaled reference box)" if r is not None else "componentwise",
            "reference": None if r is None else np.asarray(r).tolist(),
            "partition": {"components": list(comps), "edges": [list(e) for e in edges], "state_names": list(names),
                          "rule": "a state on an edge belongs to the bin above it; the outer bins are unbounded"},
            "fallback": fallback, "regions": listing, "global": global_g,
            "statement": _region_statement(a, delta, sum(e["source"] == "region" for e in listing),
                                           sum(e["source"] != "region" for e in listing)),
        }
        return RegionError(comps, edges, boxes, guarantee=json.dumps(guarantee, sort_keys=True))

    def bound(self, coverage: float, joint: bool = False) -> np.ndarray:
        """The (n,) half-widths covering ``coverage`` of the samples (see the class docstring)."""
        c = self._check_coverage(coverage)
        a = np.abs(self.errors)
        if not joint:
            return np.quantile(a, c, axis=0, method="inverted_cdf")
        ref = a.max(axis=0)
        ref = np.where(ref > 0, ref, 1.0)
        s = np.max(a / ref, axis=1)  # smallest scale that holds each sample
        return np.quantile(s, c, method="inverted_cdf") * np.where(a.max(axis=0) > 0, ref, 0.0)


def _conformal_rank(N: int, alpha: float) -> int:
    """The rank (1-based) of split conformal's threshold among N scores: ceil((N + 1)(1 - alpha))."""
    return int(math.ceil((N + 1) * (1.0 - alpha) - 1e-12))


def _pac_rank(N: int, alpha: float, delta: float) -> int:
    """The smallest rank k (1-based) with P(Binomial(N, 1 - alpha) <= k - 1) >= 1 - delta; N + 1
    when none is (the coverage of the k-th smallest of N scores is Beta(k, N - k + 1))."""
    ks = np.arange(1, N + 1)
    ok = stats.binom.cdf(ks - 1, N, 1.0 - alpha) >= 1.0 - delta
    return int(ks[np.argmax(ok)]) if ok.any() else N + 1


def _calibrate(scores: np.ndarray, alpha: float, delta, reference) -> tuple[np.ndarray, int]:
    """(half-widths (n,) float64, rank k) of the calibrated box of the |e| scores (N, n);
    ValueError when N is too small for the rank."""
    N = scores.shape[0]
    k = _conformal_rank(N, alpha) if delta is None else _pac_rank(N, alpha, float(delta))
    if k > N or N == 0:
        need = "split conformal needs N >= ceil(1/alpha) - 1" if delta is None else \
            "the PAC bound needs N with (1 - alpha)^N <= delta at least"
        raise ValueError(f"{N} samples are too few for alpha = {alpha}" + ("" if delta is None else
                         f", delta = {delta}") + f": the threshold would be sample {k} of {N} ({need}); "
                         "collect more errors or ask for a larger alpha")
    if reference is not None:
        s = np.sort(np.max(scores / reference, axis=1))[k - 1]
        return s * reference, k
    return np.sort(scores, axis=0)[k - 1], k


def _up32(half: np.ndarray) -> np.ndarray:
    """The half-widths in float32, rounded up: never below the threshold sample."""
    half32 = np.asarray(half, np.float32)
    return np.where(half32.astype(float) < half, np.nextafter(half32, np.float32(np.inf)), half32)


def _json_float(v: float):
    """A float for JSON: infinities as the strings "-inf" / "inf" (JSON has no infinity)."""
    return v if math.isfinite(v) else ("inf" if v > 0 else "-inf")


def _guarantee_json(alpha: float, delta, reference, n: int, N: int, k: int) -> dict:
    return {"method": "split conformal" if delta is None else "PAC (binomial tail)",
            "alpha": alpha, "delta": None if delta is None else float(delta), "n_samples": int(N), "rank": int(k),
            "box": "joint (scaled reference box)" if reference is not None else "componentwise",
            "reference": None if reference is None else np.asarray(reference).tolist(),
            "statement": _statement(alpha, delta, reference is not None, n)}


def _partition(regions, n: int):
    """(components, edges) of a partition given as a pair or a dict, checked against n."""
    if isinstance(regions, dict):
        if set(regions) != {"components", "edges"}:
            raise ValueError(f"regions as a dict needs exactly the keys 'components' and 'edges', got {sorted(regions)}")
        comps, edges = regions["components"], regions["edges"]
    else:
        try:
            comps, edges = regions
        except (TypeError, ValueError):
            raise ValueError("regions must be (components, edges) or {'components': ..., 'edges': ...}, e.g. "
                             "((0,), [(-8.0, 8.0)])") from None
    comps = tuple(int(c) for c in np.atleast_1d(comps))
    if any(c < 0 or c >= n for c in comps):
        raise ValueError(f"regions: components {comps} must index the {n} state components")
    edges = [tuple(map(float, np.atleast_1d(np.asarray(e, float)))) for e in edges]
    if len(edges) != len(comps):
        raise ValueError(f"regions: one list of edges per component, got {len(comps)} components and {len(edges)} "
                         "edge lists")
    return comps, edges


def _statement(alpha: float, delta, joint: bool, n: int, region: bool = False) -> str:
    what = "the whole box" if joint or n == 1 else "each component's interval (the box: >= 1 - n alpha)"
    given = " given that the true state lies in this region" if region else ""
    if delta is None:
        head = (f"Split conformal: {what} contains a new error{given} with probability >= {1 - alpha:g}, marginally "
                "over the calibration set")
    else:
        head = (f"PAC: with probability >= {1 - delta:g} over the calibration set, {what} covers at least "
                f"{1 - alpha:g} of the error distribution{given}")
    return (head + ", for errors drawn exchangeably from the distribution the samples came from; it says "
            "nothing about conditions the data did not cover.")


def _region_statement(alpha: float, delta, n_own: int, n_fallback: int = 0) -> str:
    """The guarantee of a per-region calibration: ``n_own`` regions calibrated on their own
    samples, ``n_fallback`` carrying the global box (the union bound counts only the former,
    plus the global box's one event when any region falls back)."""
    if delta is None:
        per = (f"in each region calibrated on its own samples, a new error at a true state in that region lies in the "
               f"region's box with probability >= {1 - alpha:g} (split conformal per region, marginally over the "
               "calibration set)")
    else:
        per = (f"in each region calibrated on its own samples, with probability >= {1 - delta:g} over the calibration "
               f"set the region's box covers at least {1 - alpha:g} of the errors at true states in that region; "
               + (f"all {n_own} regions calibrated on their own samples at once with probability >= "
                  f"{max(0.0, 1 - n_own * delta):g} (union bound over those {n_own})" if n_own else
                  "no region has enough samples for its own box")
               + (f"; with the global box of the {n_fallback} fallback region(s) as well, >= "
                  f"{max(0.0, 1 - (n_own + 1) * delta):g}" if n_fallback else ""))
    return ("Per region of the true state: " + per + ". A region marked 'global fallback' carries the global box and "
            "its marginal guarantee instead. This is a statement about errors drawn exchangeably from the "
            "distribution the samples came from, with the true state distributed as in the data; it says nothing "
            "about conditions the data did not cover.")
