"""Controllers given as a table on a grid (e.g. an MPC evaluated at the nodes).

Between nodes the controller is the multilinear interpolant of the table (wrapping on
periodic axes). Its range over an error box is bounded by the min/max over the nodes
of every cell the box touches (``control_set``'s default: sound for the interpolant,
and up to one cell wider than the box), or computed exactly over the box itself
(``control_set(..., table_bound="exact")``, ``bounds.table``). The estimate that
produced each extreme is kept (provenance): it is the x_hat of a counterexample.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from ..grid import Grid

__all__ = ["TabulatedController"]


@dataclass(frozen=True)
class TabulatedController:
    """u(x_hat) = multilinear interpolation of ``table`` on ``grid``.

    Args:
        grid: the table's Grid.
        table: (*grid.shape) for a scalar control or (*grid.shape, m).
        name: a label for reports.
    """

    grid: Grid
    table: jax.Array
    name: str = "table"
    # the table with periodic axes wrapped by one node (Grid.interpolate_one's layout)
    _padded: jax.Array = field(init=False, repr=False, compare=False)

    def __post_init__(self):
        t = np.asarray(self.table, dtype=np.float32)
        if t.shape == self.grid.shape:
            t = t[..., None]
        if t.ndim != self.grid.ndim + 1 or t.shape[:-1] != self.grid.shape:
            raise ValueError(f"table must have shape {self.grid.shape} or {self.grid.shape + ('m',)}, "
                             f"got {np.asarray(self.table).shape}")
        if not np.all(np.isfinite(t)):
            raise ValueError(f"table has {int((~np.isfinite(t)).sum())} non-finite entries; "
                             "fill every node with a finite control")
        object.__setattr__(self, "table", jnp.asarray(t))
        object.__setattr__(self, "_padded", self.grid.pad_periodic(self.table))

    @property
    def m(self) -> int:
        return self.table.shape[-1]

    def one(self, xhat):
        """u at one estimate (n,) -> (m,); NaN outside the table's domain (never clamped)."""
        return self.grid.interpolate_one(self._padded, xhat)

    def __call__(self, xhat, out_of_bounds: str = "raise"):
        """u for a batch of estimates (..., n) -> (..., m)."""
        return self.grid.interpolate(self.table, xhat, out_of_bounds=out_of_bounds)

    def describe(self) -> dict:
        return {"type": "TabulatedController", "name": self.name, "grid": self.grid.describe(), "m": self.m}
