"""Analytic control laws u = pi(x_hat) written in JAX for one state.

``AnalyticController(fn, monotone=True)`` declares pi monotone in each estimate
component (e.g. tan of a linear form): its range over an error box is then exactly
the min/max over the box's corners. ``check_monotone`` samples a box and warns when
the declaration is violated.
"""

from __future__ import annotations

import hashlib
import itertools
import types
import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

from .._util import digest
from .base import Controller

__all__ = ["AnalyticController"]


def _code_digest(code) -> str:
    """Byte code, names and constants of a code object, nested code objects by their own
    digest (their repr holds a memory address)."""
    consts = [_code_digest(c) if isinstance(c, types.CodeType) else repr(c) for c in code.co_consts]
    text = "|".join([code.co_code.hex(), repr(code.co_names), *consts])
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _function_digest(fn) -> str:
    """Module, qualified name, byte code and simple closure values of a Python function."""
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
                parts.append(digest(v))
            except (TypeError, ValueError):
                parts.append(type(v).__name__)
        elif callable(v):
            parts.append(_function_digest(v))
        else:
            parts.append(type(v).__name__)
    return hashlib.sha256("|".join(parts).encode()).hexdigest()[:16]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class AnalyticController(Controller):
    """u = fn(x_hat) (or fn(x_hat, params)); x_hat (n,), u (m,) or a scalar.

    Args:
        fn: the law in JAX for one estimate.
        monotone: True if fn is monotone (either direction) in each component of x_hat
            on the region of interest; the range over a box is then its corners (exact).
            verify() and control_set() sample the grid's error boxes and fall back to the
            interval inclusion, with a warning, where the samples refute it (sampling
            cannot prove it: the exact label says so).
        params: optional pytree of arrays (gains), traced: a sweep does not recompile.
        name: a label for reports.
    """

    fn: Callable = field(metadata=dict(static=True))
    monotone: bool = field(default=False, metadata=dict(static=True))
    params: Any = None
    name: str = field(default="analytic", metadata=dict(static=True))

    def one(self, xhat):
        """u at one estimate (n,) -> (m,)."""
        u = self.fn(xhat) if self.params is None else self.fn(xhat, self.params)
        return jnp.atleast_1d(u)

    def with_params(self, params) -> "AnalyticController":
        """A copy with other parameters (same pytree structure: no recompilation)."""
        return replace(self, params=params)

    def without_monotone(self) -> "AnalyticController":
        """A copy with monotone False."""
        return replace(self, monotone=False) if self.monotone else self

    def describe(self) -> dict:
        """Type, name, monotone declaration and parameters (as lists)."""
        return {"type": "AnalyticController", "name": self.name, "monotone": self.monotone,
                "params": None if self.params is None else jax.tree_util.tree_map(
                    lambda a: np.asarray(a).tolist(), self.params)}

    def fingerprint(self) -> dict:
        """The law's function (module, qualified name, byte code, simple closure values) and
        its parameters by digest; not the monotonicity declaration."""
        leaves = jax.tree_util.tree_leaves(self.params)
        return {"type": "AnalyticController", "fn": getattr(self.fn, "__qualname__", repr(self.fn)),
                "fn_digest": _function_digest(self.fn), "params_digest": digest(*leaves)}

    def corner_offsets(self, ebar) -> np.ndarray:
        """The distinct corners of the box |e| <= ebar, shape (K, n) (zero components collapse)."""
        ebar = np.asarray(ebar, float)
        choices = [(-b, b) if b > 0 else (0.0,) for b in ebar]
        return np.array(list(itertools.product(*choices)), dtype=float)

    def check_monotone(self, center, ebar, samples: int = 2000, seed: int = 0) -> bool:
        """Sample the box center +- ebar; warn (and return False) if some sample leaves the corner range."""
        center = np.asarray(center, float)
        corners = center + self.corner_offsets(ebar)
        u_c = np.asarray(self(jnp.asarray(corners, jnp.float32)))
        rng = np.random.default_rng(seed)
        pts = center + (rng.uniform(-1, 1, (samples, center.size)) * np.asarray(ebar, float))
        u_s = np.asarray(self(jnp.asarray(pts, jnp.float32)))
        tol = 1e-5 * (1 + np.abs(u_c).max())
        ok = bool(np.all(u_s >= u_c.min(0) - tol) and np.all(u_s <= u_c.max(0) + tol))
        if not ok:
            warnings.warn(f"controller {self.name!r} was declared monotone, but samples in the box around "
                          f"{center.tolist()} with half-widths {np.asarray(ebar).tolist()} leave the corner "
                          "range: its corner control set would be unsound. Declare monotone=False.",
                          stacklevel=2)
        return ok
