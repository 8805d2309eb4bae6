"""Failure sets described by their geometry, so that tools can use more than l(x)'s values.

``Discs``: obstacles in the plane, l(x) = min_i (|p - c_i| - r_i) with p = x[:2] (m).
Outside the discs this is the distance to the nearest one; it is 1-Lipschitz in p
everywhere (a minimum of 1-Lipschitz functions), which is what lets a rollout that moves
at speed v stop as soon as l > v * (time left) (a Monte Carlo kernel may use this).
"""

from __future__ import annotations

from dataclasses import dataclass

import jax.numpy as jnp
import numpy as np

__all__ = ["Discs"]


@dataclass(frozen=True)
class Discs:
    """Disc obstacles in the plane.

    Attributes:
        discs: ((c_x, c_y, r), ...), centres and radii in m (radii > 0, at least one disc).

    Calling it gives l(x) (m, float32, traceable) for one state x of shape (n,), n >= 2, whose
    first two components are the position (m); l <= 0 inside a disc.
    """

    discs: tuple[tuple[float, float, float], ...]

    def __post_init__(self):
        a = np.asarray(self.discs, dtype=float)
        if a.ndim != 2 or a.shape[1] != 3 or len(a) == 0:
            raise ValueError(f"discs must be a non-empty sequence of (c_x, c_y, r), got shape {a.shape}")
        if not np.all(np.isfinite(a)):
            raise ValueError("discs contain non-finite values")
        if np.any(a[:, 2] <= 0):
            raise ValueError(f"disc radii must be > 0, got {a[:, 2].tolist()}")
        object.__setattr__(self, "discs", tuple(tuple(float(v) for v in row) for row in a))

    @property
    def array(self) -> np.ndarray:
        """(k, 3) float64: centre x, centre y, radius."""
        return np.asarray(self.discs, dtype=float)

    def __call__(self, x):
        """l(x) = min_i (|x[:2] - c_i| - r_i) (m), a scalar for one state x (n,)."""
        obs = jnp.asarray(self.discs, jnp.float32)
        # sqrt of the squares: XLA's overflow-safe hypot costs more, for nothing at these scales
        return jnp.min(jnp.sqrt(jnp.square(x[0] - obs[:, 0]) + jnp.square(x[1] - obs[:, 1])) - obs[:, 2])
