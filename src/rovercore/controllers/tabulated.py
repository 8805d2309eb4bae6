"""Controllers given as a table on a grid (e.g. an MPC evaluated at the nodes).

Between nodes the controller is the multilinear interpolant of the table (wrapping on
periodic axes). Its range over an error box is bounded by the min/max over the nodes
of every cell the box touches (``TableBounds(range="touched")``, the default: sound for
the interpolant, and up to one cell wider than the box), or computed exactly over the
box itself (``ctrl.with_bounds(range="exact")``, ``bounds.table``). The estimate that
produced each extreme is kept (provenance): it is the x_hat of a counterexample.

A TabulatedController is a JAX pytree (the table a leaf; the grid, name and settings
static), so compiled programs take it as an argument: one program serves every table of
the same grid and shape.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import jax
import jax.numpy as jnp
import numpy as np

from .._util import digest
from ..bounds import table as table_bounds
from ..bounds.range import RangeBounds
from ..grid import Grid
from .base import Controller, check_control_count

__all__ = ["TabulatedController", "TableBounds", "RANGES"]

RANGES = ("touched", "exact")
"""The table range methods (``TableBounds.range``)."""


@dataclass(frozen=True)
class TableBounds:
    """How a table's control set is bounded (``TabulatedController.bounds``).

    Args:
        range: "touched" (default: min/max over the nodes of every cell the box touches,
            which reaches up to one cell past the box) or "exact" (the range of the
            interpolant over the box itself, ``bounds.table``). Both are sound for the
            interpolant; "exact" is tighter, but then nothing absorbs the grid's resolution
            where the control switches inside a cell (its BRT can miss falsified states
            that the touched set holds; docs/concepts/labels.md), so the touched set stays the
            default.
    """

    range: str = "touched"

    def __post_init__(self):
        if self.range not in RANGES:
            raise ValueError(f"table range must be 'touched' or 'exact', got {self.range!r}")


@jax.tree_util.register_pytree_node_class
@dataclass(frozen=True)
class TabulatedController(Controller):
    """u(x_hat) = multilinear interpolation of ``table`` on ``grid``.

    Args:
        grid: the table's Grid.
        table: (*grid.shape) for a scalar control or (*grid.shape, m).
        name: a label for reports.
        bounds: how its control set is bounded (``TableBounds``; ``with_bounds``).
    """

    grid: Grid
    table: jax.Array
    name: str = "table"
    bounds: TableBounds = TableBounds()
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
        if not isinstance(self.bounds, TableBounds):
            raise TypeError(f"bounds must be a TableBounds, got {type(self.bounds).__name__}")
        object.__setattr__(self, "table", jnp.asarray(t))
        object.__setattr__(self, "_padded", self.grid.pad_periodic(self.table))

    # a pytree: the arrays are leaves, the rest static (no validation when rebuilt, so the
    # leaves may be tracers)
    def tree_flatten(self):
        """(table, padded table) as leaves; (grid, name, bounds) static."""
        return (self.table, self._padded), (self.grid, self.name, self.bounds)

    @classmethod
    def tree_unflatten(cls, static, leaves):
        """The controller of ``tree_flatten``'s parts (not validated again)."""
        obj = object.__new__(cls)
        for name, value in zip(("grid", "name", "bounds", "table", "_padded"), static + tuple(leaves)):
            object.__setattr__(obj, name, value)
        return obj

    @property
    def m(self) -> int:
        """Number of controls."""
        return self.table.shape[-1]

    def one(self, xhat):
        """u at one estimate (n,) -> (m,); NaN outside the table's domain (never clamped)."""
        return self.grid.interpolate_one(self._padded, xhat)

    def __call__(self, xhat, out_of_bounds: str = "raise"):
        """u for a batch of estimates (..., n) -> (..., m)."""
        return self.grid.interpolate(self.table, xhat, out_of_bounds=out_of_bounds)

    def describe(self) -> dict:
        """Type, name, the table's grid and the control count."""
        return {"type": "TabulatedController", "name": self.name, "grid": self.grid.describe(), "m": self.m}

    def fingerprint(self) -> dict:
        """The table's grid and its numbers by digest (not the bound settings)."""
        return {"type": "TabulatedController", "grid": self.grid.describe(),
                "table_digest": digest(self.table)}

    # ------------------------------------------------------------ the protocol
    def with_bounds(self, **settings) -> "TabulatedController":
        """A copy whose control sets use other ``TableBounds`` settings (range=)."""
        return replace(self, bounds=replace(self.bounds, **settings))

    def check(self, grid: Grid, dynamics=None) -> int:
        """m, after refusing a verification grid with another axis count than the table's, or
        dynamics with another control count."""
        if self.grid.ndim != grid.ndim:
            raise ValueError(f"the table has {self.grid.ndim} axes, the verification grid {grid.ndim}")
        return check_control_count(self.name, int(self.m), dynamics)

    def range_bounds(self, grid: Grid, ebars, u_lo, u_hi, *, progress: bool = True,
                     parallel: dict | None = None) -> RangeBounds:
        """Bounds (n_boxes, *grid.shape, m) over the error boxes ebars (n_boxes, n): the touched
        cells' nodes (conservative) or, with ``bounds.range == "exact"``, the interpolant's
        exact range over each box; provenance a ``bounds.table.TableProvenance``."""
        if self.bounds.range == "exact":
            return table_bounds.exact_range_bounds(self, grid, ebars, u_lo, u_hi, progress)
        return table_bounds.touched_range_bounds(self, grid, ebars, u_lo, u_hi)

    def node_range_bounds(self, grid: Grid, boxes, u_lo, u_hi, *, progress: bool = True,
                          parallel: dict | None = None) -> RangeBounds | None:
        """With ``bounds.range == "touched"``: the touched cells of every node's own box, boxes
        (n_slices, *grid.shape, n) (``bounds.table.touched_node_bounds``: range min/max
        queries); None with "exact" (the level boxes then go through ``range_bounds``)."""
        if self.bounds.range != "touched":
            return None
        return table_bounds.touched_node_bounds(self, grid, boxes, u_lo, u_hi)

    def worst_error_program(self, ebar_max, u_lo, u_hi):
        """The exact minimiser of c . clip(pi(x + e)) over the box's candidates
        (``bounds.table.box_argmin``, boxes up to ebar_max (n,)): (x, eb, c) -> e."""
        widths = table_bounds.box_widths(self.grid, ebar_max)
        padded = table_bounds.padded_table(self)
        return lambda x, eb, c: table_bounds.box_argmin(self, padded, x, eb, c, widths, u_lo, u_hi)

    def extreme_errors(self, x, ebar, ebar_max) -> list:
        """The points of the box x +- ebar where each control component of the interpolant is
        smallest and largest (exact; 2 m errors (n,)); ``ebar_max`` sizes one compiled search."""
        widths = table_bounds.box_widths(self.grid, np.asarray(ebar_max))
        return [table_bounds.interpolant_extreme_error(self, x, ebar, j, which, widths)
                for j in range(self.m) for which in ("lo", "hi")]

    @property
    def worst_case_label(self) -> str:
        """How rollouts and falsifiers pick the worst error (with ``worst_error_program``)."""
        return "exact table extremes over the box"
