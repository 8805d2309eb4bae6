"""ValueFunction: values on a grid at saved times, queries, BRT masks, volumes, saving.

Sign convention: V <= 0 is the backward reachable set/tube (failure reachable), V > 0
safe. ``times`` are the solver's times (for a backward solve they decrease, e.g.
0, -1, ..., -T); ``time_to_go(t)`` relates them to a horizon.
"""

from __future__ import annotations

import json
import os
import shutil
import tempfile
from dataclasses import dataclass, field
from functools import cached_property
from typing import Any

import jax.numpy as jnp
import numpy as np
import xarray as xr

from .grid import Grid

__all__ = ["ValueFunction", "node_gradient", "grid_dataset", "save_dataset", "open_dataset",
           "load_value_function", "atomic_write_dir", "atomic_path"]


def node_gradient(grid: Grid, values) -> np.ndarray:
    """Central-difference gradient of node values (*shape,) -> (*shape, ndim); periodic axes
    wrap, the others are one-sided at the boundary (numpy.gradient)."""
    v = np.asarray(values, float)
    out = []
    for i, dx in enumerate(grid.spacing):
        if grid.is_periodic(i):
            out.append((np.roll(v, -1, i) - np.roll(v, 1, i)) / (2 * dx))
        else:
            out.append(np.gradient(v, dx, axis=i))
    return np.stack(out, -1)


@dataclass(frozen=True)
class ValueFunction:
    """V at the saved times.

    Attributes:
        values: (len(times), *grid.shape) array.
        times: (len(times),) solver times (s), in integration order.
        grid: the Grid.
        metadata: what was computed (scheme, mode, Hamiltonian, ...), JSON-ready.
    """

    values: Any
    times: np.ndarray
    grid: Grid
    metadata: dict = field(default_factory=dict)

    def __post_init__(self):
        v = np.asarray(self.values) if not hasattr(self.values, "shape") else self.values
        if tuple(v.shape) != (len(self.times),) + self.grid.shape:
            raise ValueError(f"values must have shape {(len(self.times),) + self.grid.shape}, got {v.shape}")

    @cached_property
    def gradients(self):
        """grad V at every saved slice, (len(times), *grid.shape, ndim) float32 (JAX array),
        by ``node_gradient``; computed once per ValueFunction (the falsifiers, rollouts and
        consistency checks all steer by it)."""
        return jnp.asarray(np.stack([node_gradient(self.grid, v) for v in self.values]), jnp.float32)

    def _slice(self, t) -> Any:
        """Values at solver time t: a saved slice, or linear in time between two."""
        times = np.asarray(self.times, float)
        t = float(t)
        lo, hi = min(times[0], times[-1]), max(times[0], times[-1])
        tol = 1e-9 * max(1.0, abs(lo), abs(hi))
        if not (lo - tol <= t <= hi + tol):
            raise ValueError(f"t = {t} lies outside the saved times [{lo}, {hi}]")
        order = np.argsort(times)
        ts = times[order]
        k = int(np.clip(np.searchsorted(ts, t), 1, len(ts) - 1))
        t0, t1 = ts[k - 1], ts[k]
        w = 0.0 if t1 == t0 else (t - t0) / (t1 - t0)
        w = float(np.clip(w, 0.0, 1.0))
        i0, i1 = order[k - 1], order[k]
        if w <= 1e-12:
            return self.values[i0]
        if w >= 1 - 1e-12:
            return self.values[i1]
        return (1 - w) * self.values[i0] + w * self.values[i1]

    def at(self, x, t: float | None = None, out_of_bounds: str = "raise"):
        """V(x, t) by multilinear interpolation (x of shape (..., ndim)); t defaults to the last time."""
        t = self.times[-1] if t is None else t
        return self.grid.interpolate(self._slice(t), x, out_of_bounds=out_of_bounds)

    def brt(self, t: float | None = None) -> np.ndarray:
        """Boolean mask of nodes with V <= 0 at solver time t (default: the last time)."""
        t = self.times[-1] if t is None else t
        return np.asarray(self._slice(t) <= 0)

    def volume(self, t: float | None = None) -> float:
        """Number of BRT nodes times the cell volume (state units, e.g. m^2 rad)."""
        return float(self.brt(t).sum()) * self.grid.cell_volume

    # ---------------------------------------------------------------- storage
    def to_xarray(self, name: str = "value"):
        """The values as an ``xarray.Dataset`` (dims time, x0 .. x{n-1}; grid and metadata as JSON
        attributes), the layout ``save`` writes and ``from_xarray`` reads."""
        ds = grid_dataset(self.grid, {name: np.asarray(self.values)}, time=np.asarray(self.times, float))
        ds.attrs["metadata"] = json.dumps(self.metadata, default=_json_default)
        return ds

    @classmethod
    def from_xarray(cls, ds, name: str = "value") -> "ValueFunction":
        """The ValueFunction held in a dataset written by ``to_xarray``."""
        g = json.loads(ds.attrs["grid"])
        grid = Grid(g["lo"], g["hi"], g["shape"], g["periodic_dims"])
        return cls(np.asarray(ds[name].values), np.asarray(ds["time"].values), grid,
                   json.loads(ds.attrs.get("metadata", "{}")))

    def save(self, path: str | os.PathLike) -> str:
        """Write to netCDF (.nc) or zarr (.zarr), atomically (temporary name, then rename)."""
        return save_dataset(self.to_xarray(), path)


def grid_dataset(grid: Grid, arrays: dict, time=None):
    """An xarray Dataset of arrays on ``grid`` (dims x0 .. x{n-1}, preceded by "time" when
    ``time`` (S,) is given), with the grid's description in its attributes.

    Args:
        grid: the Grid the arrays live on.
        arrays: name -> array of shape (*grid.shape,), or (S, *grid.shape) with ``time``.
        time: (S,) times (s) of the leading axis, or None for arrays without one.

    Returns:
        an ``xarray.Dataset`` ready for ``save_dataset``.
    """
    dims = (() if time is None else ("time",)) + tuple(f"x{i}" for i in range(grid.ndim))
    coords = {} if time is None else {"time": time}
    coords.update({f"x{i}": a for i, a in enumerate(grid.axes)})
    ds = xr.Dataset({k: (dims, v) for k, v in arrays.items()}, coords=coords)
    ds.attrs["grid"] = json.dumps(grid.describe())
    return ds


def load_value_function(path) -> ValueFunction:
    """Read a ValueFunction written by ``ValueFunction.save`` (.nc or .zarr)."""
    return ValueFunction.from_xarray(open_dataset(path))


def _json_default(o):
    if isinstance(o, (np.integer,)):
        return int(o)
    if isinstance(o, (np.floating,)):
        return float(o)
    if hasattr(o, "tolist"):
        return np.asarray(o).tolist()
    return str(o)


def atomic_path(path: str | os.PathLike) -> tuple[str, str]:
    """(final, temporary) paths in the same folder, for write-then-rename."""
    final = os.fspath(path)
    folder = os.path.dirname(os.path.abspath(final))
    os.makedirs(folder, exist_ok=True)
    tmp = tempfile.mktemp(prefix="." + os.path.basename(final) + ".", suffix=".tmp", dir=folder)
    return final, tmp


def atomic_write_dir(tmp: str, final: str) -> None:
    """Move the finished file or folder ``tmp`` onto ``final``, replacing what was there
    (a zarr store is a folder, which ``os.replace`` alone cannot put over an existing one)."""
    if os.path.isdir(final):
        shutil.rmtree(final)
    elif os.path.exists(final):
        os.remove(final)
    os.replace(tmp, final)


def save_dataset(ds, path) -> str:
    """Write an ``xarray.Dataset`` to netCDF (.nc, h5netcdf) or zarr (.zarr) atomically:
    written under a temporary name beside ``path``, then renamed; returns the final path."""
    final, tmp = atomic_path(path)
    try:
        if final.endswith(".zarr"):
            # not consolidated: zarr 3 warns that consolidated metadata is outside its spec
            ds.to_zarr(tmp, mode="w", consolidated=False)
            atomic_write_dir(tmp, final)
        elif final.endswith(".nc"):
            ds.to_netcdf(tmp, engine="h5netcdf")
            os.replace(tmp, final)
        else:
            raise ValueError(f"unknown result format for {final!r}: use a .nc (netCDF) or .zarr path")
    finally:
        if os.path.exists(tmp):
            shutil.rmtree(tmp, ignore_errors=True) if os.path.isdir(tmp) else os.remove(tmp)
    return final


def open_dataset(path):
    """Load a dataset written by ``save_dataset`` (.nc or .zarr) fully into memory;
    FileNotFoundError naming the path when there is none."""
    path = os.fspath(path)
    if not os.path.exists(path):
        raise FileNotFoundError(f"no saved result at {path!r}")
    if path.endswith(".zarr"):
        return xr.open_zarr(path, consolidated=False).load()  # reads consolidated stores too
    return xr.load_dataset(path, engine="h5netcdf")
