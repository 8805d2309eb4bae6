"""Uniform Cartesian grids: axes, spacing, periodic axes, multilinear interpolation.

A `Grid` is a static description (plain Python tuples, hashable) so that it can be
a static argument of jitted functions; the arrays it produces are built on demand.

Conventions
-----------
* A non-periodic axis has nodes lo, lo + dx, ..., hi with dx = (hi - lo) / (n - 1).
* A periodic axis excludes its upper bound: nodes lo, ..., hi - dx with
  dx = (hi - lo) / n, and ``hi`` wraps onto ``lo``.
* Values on the grid have shape ``grid.shape`` (or ``(..., *grid.shape)``); states
  have their components last, ``(..., ndim)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Sequence

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["Grid"]


def _is_tracer(x) -> bool:
    return isinstance(x, jax.core.Tracer)


@dataclass(frozen=True, init=False)
class Grid:
    """A uniform Cartesian grid.

    Args:
        lo: lower bounds, one per axis (state units, e.g. m or rad).
        hi: upper bounds, one per axis; on a periodic axis ``hi`` is the image of ``lo``.
        shape: number of nodes per axis (>= 2).
        periodic_dims: indices of the periodic axes.
    """

    lo: tuple[float, ...]
    hi: tuple[float, ...]
    shape: tuple[int, ...]
    periodic_dims: tuple[int, ...]

    def __init__(self, lo: Sequence[float], hi: Sequence[float], shape: Sequence[int],
                 periodic_dims: Sequence[int] | int = ()):
        lo_t = tuple(float(v) for v in np.atleast_1d(np.asarray(lo, dtype=float)))
        hi_t = tuple(float(v) for v in np.atleast_1d(np.asarray(hi, dtype=float)))
        try:
            shape_t = tuple(int(s) for s in np.atleast_1d(shape))
        except (TypeError, ValueError) as exc:
            raise ValueError(f"Grid shape must be a sequence of integers, got {shape!r}") from exc
        if isinstance(periodic_dims, (int, np.integer)):
            periodic_dims = (int(periodic_dims),)
        per = tuple(sorted(set(int(d) for d in periodic_dims)))
        n = len(lo_t)
        if not (len(hi_t) == n == len(shape_t)):
            raise ValueError(
                f"Grid lo, hi and shape must have the same length; got {len(lo_t)}, "
                f"{len(hi_t)} and {len(shape_t)}")
        if n == 0:
            raise ValueError("Grid needs at least one axis")
        for i in range(n):
            if not (math.isfinite(lo_t[i]) and math.isfinite(hi_t[i])):
                raise ValueError(f"Grid axis {i}: bounds must be finite, got lo={lo_t[i]}, hi={hi_t[i]}")
            if not lo_t[i] < hi_t[i]:
                raise ValueError(
                    f"Grid axis {i}: lo must be < hi, got lo={lo_t[i]}, hi={hi_t[i]}; swap them")
            if shape_t[i] < 2:
                raise ValueError(f"Grid axis {i}: needs at least 2 nodes, got {shape_t[i]}")
        for d in per:
            if not 0 <= d < n:
                raise ValueError(f"periodic_dims has axis {d}, but the grid has {n} axes")
        object.__setattr__(self, "lo", lo_t)
        object.__setattr__(self, "hi", hi_t)
        object.__setattr__(self, "shape", shape_t)
        object.__setattr__(self, "periodic_dims", per)

    # ------------------------------------------------------------------ geometry
    @property
    def ndim(self) -> int:
        """Number of axes (the state dimension n)."""
        return len(self.shape)

    @property
    def size(self) -> int:
        """Number of nodes, the product of ``shape``."""
        return int(np.prod(self.shape))

    def is_periodic(self, axis: int) -> bool:
        """Whether axis ``axis`` wraps (hi is the image of lo)."""
        return axis in self.periodic_dims

    def wrap(self, x) -> jax.Array:
        """States (..., ndim) with periodic components mapped into [lo, hi) (others unchanged)."""
        x = jnp.asarray(x)
        if not self.periodic_dims:
            return x
        lo = jnp.asarray(self.lo, x.dtype)
        period = jnp.asarray([h - l for l, h in zip(self.lo, self.hi)], x.dtype)
        per = np.array([self.is_periodic(i) for i in range(self.ndim)])
        return jnp.where(per, x - period * jnp.floor((x - lo) / period), x)

    @property
    def spacing(self) -> tuple[float, ...]:
        """Node spacing per axis (state units)."""
        return tuple(
            (h - l) / (n if self.is_periodic(i) else n - 1)
            for i, (l, h, n) in enumerate(zip(self.lo, self.hi, self.shape)))

    @property
    def cell_volume(self) -> float:
        """Volume of one cell (product of the spacings), e.g. m^2 rad."""
        return float(np.prod(self.spacing))

    @property
    def axes(self) -> tuple[np.ndarray, ...]:
        """Node coordinates per axis, each of shape (shape[i],), float64."""
        return tuple(l + d * np.arange(n) for l, d, n in zip(self.lo, self.spacing, self.shape))

    def states(self, dtype=np.float64) -> np.ndarray:
        """All nodes, shape (*shape, ndim)."""
        mesh = np.meshgrid(*self.axes, indexing="ij")
        return np.stack(mesh, axis=-1).astype(dtype)

    def coordinates(self, dtype=jnp.float32) -> tuple[jax.Array, ...]:
        """Node coordinates as ndim arrays of shape ``shape`` each (component first)."""
        return tuple(
            jnp.asarray(a, dtype).reshape([-1 if j == i else 1 for j in range(self.ndim)])
            * jnp.ones(self.shape, dtype)
            for i, a in enumerate(self.axes))

    def with_shape(self, shape: Sequence[int]) -> "Grid":
        """The same domain and periodic axes with ``shape`` nodes per axis."""
        return Grid(self.lo, self.hi, shape, self.periodic_dims)

    def describe(self) -> dict:
        """JSON-ready description: lo, hi, shape, periodic_dims and spacing (state units)."""
        return {"lo": list(self.lo), "hi": list(self.hi), "shape": list(self.shape),
                "periodic_dims": list(self.periodic_dims), "spacing": list(self.spacing)}

    # --------------------------------------------------------------- positions
    def _check_states(self, x) -> jax.Array:
        x = jnp.asarray(x)
        if x.ndim == 0 or x.shape[-1] != self.ndim:
            raise ValueError(
                f"states must have shape (..., {self.ndim}) for this {self.ndim}-D grid, got {x.shape}")
        return x

    def _position(self, x: jax.Array) -> jax.Array:
        """Fractional node index per axis, periodic axes wrapped into [0, n)."""
        lo = jnp.asarray(self.lo, x.dtype if jnp.issubdtype(x.dtype, jnp.floating) else jnp.float32)
        pos = (x - lo) / jnp.asarray(self.spacing, lo.dtype)
        per = np.array([self.is_periodic(i) for i in range(self.ndim)])
        if per.any():
            # floor form, not jnp.mod: XLA's float remainder is a scalar library call on a CPU
            n = jnp.asarray(self.shape, pos.dtype)
            pos = jnp.where(per, pos - n * jnp.floor(pos / n), pos)
        return pos

    def in_domain(self, x) -> jax.Array:
        """True where every non-periodic component lies in [lo, hi]. Shape (...)."""
        x = self._check_states(x)
        ok = jnp.ones(x.shape[:-1], bool)
        for i in range(self.ndim):
            if not self.is_periodic(i):
                ok = ok & (x[..., i] >= self.lo[i]) & (x[..., i] <= self.hi[i])
        return ok

    def _raise_outside(self, x) -> None:
        if _is_tracer(x):
            raise TypeError(
                "out_of_bounds='raise' needs concrete states; inside jit/vmap use out_of_bounds='nan'")
        inside = np.asarray(self.in_domain(x))
        if not inside.all():
            bad = np.asarray(x).reshape(-1, self.ndim)[~inside.reshape(-1)][0]
            raise ValueError(
                f"state {bad.tolist()} lies outside the grid domain lo={list(self.lo)}, "
                f"hi={list(self.hi)} (non-periodic axes are not extended); enlarge the grid "
                "or pass out_of_bounds='nan'")

    def nearest_index(self, x, out_of_bounds: str = "raise") -> jax.Array:
        """Index of the nearest node, shape (..., ndim) int32 (a lookup, not an interpolation)."""
        x = self._check_states(x)
        if out_of_bounds == "raise":
            self._raise_outside(x)
        idx = jnp.round(self._position(x)).astype(jnp.int32)
        shape = jnp.asarray(self.shape, jnp.int32)
        per = np.array([self.is_periodic(i) for i in range(self.ndim)])
        return jnp.where(per, jnp.mod(idx, shape), jnp.clip(idx, 0, shape - 1))

    def pad_periodic(self, values) -> jax.Array:
        """Node values (*shape, ...) with the first node repeated after the last on every
        periodic axis: the layout ``interpolate_one`` reads."""
        values = jnp.asarray(values)
        if values.shape[: self.ndim] != self.shape:
            raise ValueError(f"values must have leading shape {self.shape} (the grid's), got {values.shape}")
        for i in self.periodic_dims:
            values = jnp.concatenate([values, jax.lax.slice_in_dim(values, 0, 1, axis=i)], axis=i)
        return values

    def _cell(self, padded, x):
        """The 2^ndim block of ``pad_periodic(values)`` at the corners of x's cell, the
        fractions of x in it and whether x is inside the domain; x (ndim,). Traceable."""
        x = jnp.asarray(x)
        if x.shape != (self.ndim,):
            raise ValueError(f"x must be one state of shape ({self.ndim},), got {x.shape}")
        dtype = jnp.result_type(padded.dtype, jnp.float32)
        x = x.astype(dtype)
        pos = (x - jnp.asarray(self.lo, dtype)) / jnp.asarray(self.spacing, dtype)
        inside = jnp.bool_(True)
        for i, n in enumerate(self.shape):
            if self.is_periodic(i):
                # one component at a time: a where over the whole vector is slower in vmapped rollouts
                pos = pos.at[i].set(pos[i] - n * jnp.floor(pos[i] / n))
            else:
                inside = inside & (x[i] >= self.lo[i]) & (x[i] <= self.hi[i])
        ints = jnp.floor(pos).astype(jnp.int32)
        base = [jnp.clip(ints[i], 0, n - 1 if self.is_periodic(i) else n - 2) for i, n in enumerate(self.shape)]
        frac = pos - jnp.stack(base)
        start = tuple(base) + (jnp.int32(0),) * (padded.ndim - self.ndim)
        block = jax.lax.dynamic_slice(padded, start, (2,) * self.ndim + padded.shape[self.ndim:])
        return block, frac, inside

    def interpolate_one(self, padded, x) -> jax.Array:
        """Multilinear interpolation at one state x (ndim,) of ``pad_periodic(values)``;
        NaN outside the domain on a non-periodic axis (never clamped). Traceable.

        The same interpolant as ``interpolate(..., out_of_bounds="nan")``, read as one
        2^ndim block (a dynamic slice; under vmap one block gather instead of 2^ndim point
        gathers), the form the falsifiers' closed-loop rollouts use.

        Args:
            padded: ``pad_periodic(values)``, node values with trailing dims carried along.
            x: one state (ndim,), state units.

        Returns:
            the interpolated value, of shape ``padded.shape[ndim:]``.
        """
        v, frac, inside = self._cell(padded, x)
        for i in range(self.ndim):  # blend away the leading axis each time
            v = v[0] + frac[i] * (v[1] - v[0])
        return jnp.where(inside, v, jnp.nan)

    def cell_corners(self, padded, x) -> jax.Array:
        """The node values (2,) * ndim + trailing at the corners of the cell that holds x
        (ndim,), read from ``pad_periodic(values)``; NaN outside the domain on a
        non-periodic axis. Traceable."""
        v, _, inside = self._cell(padded, x)
        return jnp.where(inside, v, jnp.nan)

    def interpolate(self, values, x, out_of_bounds: str = "raise") -> jax.Array:
        """Multilinear interpolation of node values at states x.

        Args:
            values: (*shape, ...) node values; trailing dims are carried along.
            x: (..., ndim) states.
            out_of_bounds: "raise" (default) raises a ValueError for a state outside the
                domain on a non-periodic axis; "nan" returns NaN there. Never clamps.

        Returns:
            (..., *values.shape[ndim:]) interpolated values.
        """
        if out_of_bounds not in ("raise", "nan"):
            raise ValueError(f"out_of_bounds must be 'raise' or 'nan', got {out_of_bounds!r}")
        values = jnp.asarray(values)
        if values.shape[: self.ndim] != self.shape:
            raise ValueError(
                f"values must have leading shape {self.shape} (the grid's), got {values.shape}")
        x = self._check_states(x)
        if out_of_bounds == "raise":
            self._raise_outside(x)
        dtype = jnp.result_type(values.dtype, jnp.float32)
        pos = self._position(x.astype(dtype))
        base = jnp.floor(pos)
        frac = pos - base
        base = base.astype(jnp.int32)
        trailing = values.shape[self.ndim:]
        out = jnp.zeros(x.shape[:-1] + trailing, dtype)
        for corner in np.ndindex(*([2] * self.ndim)):
            idx = []
            w = jnp.ones(x.shape[:-1], dtype)
            for i, c in enumerate(corner):
                n = self.shape[i]
                j = base[..., i] + c
                if self.is_periodic(i):
                    # base is in [0, n] (pos was wrapped): a select, not an integer modulo;
                    # NaN states' indices are clipped into range (their result is NaN anyway)
                    j = jnp.clip(jnp.where(j >= n, j - n, j), 0, n - 1)
                else:
                    # A state exactly on hi has frac 0 at base n-1; clip only the
                    # index whose weight is zero there (and the weights of NaN states).
                    j = jnp.clip(j, 0, n - 1)
                idx.append(j)
                w = w * (frac[..., i] if c else 1.0 - frac[..., i])
            w = w.reshape(w.shape + (1,) * len(trailing))
            out = out + w * values[tuple(idx)]
        if out_of_bounds == "nan":
            inside = self.in_domain(x).reshape(x.shape[:-1] + (1,) * len(trailing))
            out = jnp.where(inside, out, jnp.nan)
        return out
