"""Perception error bounds: |e_i| <= ebar_i(t) componentwise, t the forward time (s).

* ``BoxError(bound)``: a constant box (0 = that component is perceived exactly).
* ``GrowingBoxError(rate, start=0.0)``: ebar(t) = rate * max(t - start, 0), t the
  time since the error was last reset (a rover driving with its lights off).
* any callable ``bound(t) -> (n,)`` (written in JAX if it is to be traced).
* ``ErrorSamples(errors)``: observed errors (N, n); ``bound(coverage)`` gives a box.

Every bound is evaluated with ``error_bound(error, t)`` and is validated: finite and
non-negative.
"""

from __future__ import annotations

import csv
from dataclasses import dataclass, field
from typing import Any, Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["BoxError", "GrowingBoxError", "ErrorSamples", "error_bound", "as_error", "describe_error"]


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

    def __post_init__(self):
        if isinstance(self.bound, (list, tuple, float, int, np.ndarray)):
            object.__setattr__(self, "bound", jnp.asarray(_vector(self.bound, "BoxError bound"), jnp.float32))

    def __call__(self, t):
        return self.bound

    @property
    def time_invariant(self) -> bool:
        return True

    def scaled(self, s) -> "BoxError":
        return BoxError(jnp.asarray(self.bound) * s)

    def describe(self) -> dict:
        return {"type": "BoxError", "bound": np.asarray(self.bound).tolist()}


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
        return self.rate * jnp.maximum(t - self.start, 0.0)

    @property
    def time_invariant(self) -> bool:
        return False

    def scaled(self, s) -> "GrowingBoxError":
        return GrowingBoxError(jnp.asarray(self.rate) * s, self.start)

    def describe(self) -> dict:
        return {"type": "GrowingBoxError", "rate": np.asarray(self.rate).tolist(),
                "start": float(np.asarray(self.start))}


@dataclass(frozen=True)
class CallableError:
    """Wraps a user's ``bound(t) -> (n,)``."""

    fn: Callable

    def __call__(self, t):
        return jnp.asarray(self.fn(t))

    @property
    def time_invariant(self) -> bool:
        return False

    def scaled(self, s):
        return CallableError(lambda t: s * jnp.asarray(self.fn(t)))

    def describe(self) -> dict:
        return {"type": "callable", "fn": getattr(self.fn, "__name__", repr(self.fn))}


def as_error(error):
    """Normalise a user's error specification to an object with __call__(t)."""
    if isinstance(error, (BoxError, GrowingBoxError, CallableError)):
        return error
    if isinstance(error, ErrorSamples):
        raise TypeError("ErrorSamples are data, not a bound: use samples.bound(coverage) to get a BoxError")
    if callable(error):
        return CallableError(error)
    return BoxError(error)


def error_bound(error, t, n: int | None = None) -> np.ndarray:
    """Concrete ebar(t) (n,), validated (finite, >= 0, right length)."""
    e = as_error(error)
    b = np.atleast_1d(np.asarray(e(t), dtype=float))
    if n is not None and b.shape != (n,):
        raise ValueError(f"the error bound at t={t} has shape {b.shape}; the state has {n} components, "
                         f"so give one half-width per component (0 where the state is perceived exactly)")
    if not np.all(np.isfinite(b)):
        raise ValueError(f"the error bound at t={t} is not finite: {b.tolist()}")
    if np.any(b < 0):
        raise ValueError(f"the error bound at t={t} is negative: {b.tolist()}; half-widths must be >= 0")
    return b


def describe_error(error) -> dict:
    return as_error(error).describe()


@dataclass(frozen=True)
class ErrorSamples:
    """Observed perception errors e = x_hat - x, shape (N, n).

    ``bound(coverage)`` is the *componentwise* coverage quantile of |e|: for each
    component i the smallest b_i with P(|e_i| <= b_i) >= coverage (the empirical
    quantile with the inverted-CDF definition, so that at least that fraction of the
    samples lie inside, per component). ``bound(coverage, joint=True)`` is the *joint* definition:
    the smallest scaling s of a reference box r (the componentwise maxima of |e|) such
    that at least ``coverage`` of the samples satisfy |e_i| <= s r_i for all i at once.
    """

    errors: np.ndarray
    names: tuple[str, ...] = field(default=())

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

    @property
    def n(self) -> int:
        return self.errors.shape[1]

    @classmethod
    def from_csv(cls, path, columns: Sequence[str], scale: Sequence[float] | None = None) -> "ErrorSamples":
        """Read the named columns of a CSV file (optionally multiplied by ``scale``, e.g. deg -> rad)."""
        with open(path, newline="") as fh:
            reader = csv.DictReader(fh)
            missing = [c for c in columns if c not in (reader.fieldnames or [])]
            if missing:
                raise ValueError(f"{path}: no column(s) {missing}; the file has {reader.fieldnames}")
            rows = []
            for k, row in enumerate(reader):
                try:
                    rows.append([float(row[c]) for c in columns])
                except ValueError as exc:
                    raise ValueError(f"{path}, data row {k + 1}: {exc}") from exc
        e = np.asarray(rows, dtype=float).reshape(-1, len(columns))
        if scale is not None:
            e = e * np.asarray(scale, dtype=float)
        return cls(e, tuple(columns))

    def _check_coverage(self, coverage: float) -> float:
        c = float(coverage)
        if not (0.0 < c <= 1.0) or not np.isfinite(c):
            raise ValueError(f"coverage must be in (0, 1], got {coverage}")
        return c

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
