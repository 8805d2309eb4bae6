"""Analytic control laws u = pi(x_hat) written in JAX for one state.

``AnalyticController(fn, monotone=True)`` declares pi monotone in each estimate
component (e.g. tan of a linear form): its range over an error box is then exactly
the min/max over the box's corners. ``check_monotone`` samples a box and warns when
the declaration is violated.
"""

from __future__ import annotations

import itertools
import warnings
from dataclasses import dataclass, field, replace
from typing import Any, Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["AnalyticController"]


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class AnalyticController:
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
        u = self.fn(xhat) if self.params is None else self.fn(xhat, self.params)
        return jnp.atleast_1d(u)

    def __call__(self, xhat):
        """pi for a batch of estimates (..., n) -> (..., m)."""
        xhat = jnp.asarray(xhat)
        flat = xhat.reshape(-1, xhat.shape[-1])
        out = jax.vmap(self.one)(flat)
        return out.reshape(xhat.shape[:-1] + out.shape[-1:])

    def with_params(self, params) -> "AnalyticController":
        return replace(self, params=params)

    def describe(self) -> dict:
        return {"type": "AnalyticController", "name": self.name, "monotone": self.monotone,
                "params": None if self.params is None else jax.tree_util.tree_map(
                    lambda a: np.asarray(a).tolist(), self.params)}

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
