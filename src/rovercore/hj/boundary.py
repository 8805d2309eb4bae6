"""Boundary conditions: ghost-node padding of a value array along one axis.

Each condition is a function ``pad(values, width, axis) -> padded`` that adds
``width`` ghost nodes on both sides of ``axis``. Schemes pad once per axis and then
work on whole-array slices (no per-line vmap).
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["periodic", "extrapolate", "extrapolate_away_from_zero", "BOUNDARY_CONDITIONS", "take"]


def take(a, start: int, stop: int | None, axis: int):
    """``a[..., start:stop, ...]`` along ``axis`` (a static slice)."""
    idx = [slice(None)] * a.ndim
    idx[axis] = slice(start, stop)
    return a[tuple(idx)]


def _ramp(width: int, axis: int, ndim: int, dtype, reverse: bool):
    k = jnp.arange(width, 0, -1) if reverse else jnp.arange(1, width + 1)
    shape = [1] * ndim
    shape[axis] = width
    return k.astype(dtype).reshape(shape)


def periodic(values, width: int, axis: int):
    """Wrap: the last nodes pad the start and the first nodes pad the end."""
    n = values.shape[axis]
    return jnp.concatenate([take(values, n - width, n, axis), values, take(values, 0, width, axis)], axis)


def extrapolate(values, width: int, axis: int):
    """Linear extrapolation of the two outermost nodes on each side."""
    n = values.shape[axis]
    v0, v1 = take(values, 0, 1, axis), take(values, 1, 2, axis)
    vn, vm = take(values, n - 1, n, axis), take(values, n - 2, n - 1, axis)
    left = v0 + (v0 - v1) * _ramp(width, axis, values.ndim, values.dtype, reverse=True)
    right = vn + (vn - vm) * _ramp(width, axis, values.ndim, values.dtype, reverse=False)
    return jnp.concatenate([left, values, right], axis)


def extrapolate_away_from_zero(values, width: int, axis: int):
    """Extrapolate with the outermost slope's magnitude, away from zero (sign-preserving).

    Ghost values keep the sign of the boundary node and grow in magnitude, so a
    boundary never creates a spurious zero level set (the usual choice for signed
    distance-like values on non-periodic axes).
    """
    n = values.shape[axis]
    v0, v1 = take(values, 0, 1, axis), take(values, 1, 2, axis)
    vn, vm = take(values, n - 1, n, axis), take(values, n - 2, n - 1, axis)
    left = v0 + jnp.sign(v0) * jnp.abs(v1 - v0) * _ramp(width, axis, values.ndim, values.dtype, reverse=True)
    right = vn + jnp.sign(vn) * jnp.abs(vn - vm) * _ramp(width, axis, values.ndim, values.dtype, reverse=False)
    return jnp.concatenate([left, values, right], axis)


BOUNDARY_CONDITIONS = {
    "periodic": periodic,
    "extrapolate": extrapolate,
    "extrapolate_away_from_zero": extrapolate_away_from_zero,
}
