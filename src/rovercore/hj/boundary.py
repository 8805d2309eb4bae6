"""Boundary conditions: ghost-node padding of a value array along one axis.

Each condition is a function ``pad(values, width, axis) -> padded`` that adds
``width`` ghost nodes on both sides of ``axis``. Schemes pad once per axis and then
work on whole-array slices (no per-line vmap).

An extrapolated boundary models nothing outside the grid: a characteristic that leaves
carries the extrapolated values. ``rovercore.verify`` therefore counts leaving as
failure by default (docs/concepts/domain.md) and pads the marked boundary nodes with
``failure_ghosts``.
"""

from __future__ import annotations

import jax.numpy as jnp

__all__ = ["periodic", "extrapolate", "extrapolate_away_from_zero", "failure_ghosts", "BOUNDARY_CONDITIONS", "take"]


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


def failure_ghosts(pad, lo_mask, hi_mask, level):
    """``pad`` with failure outside the masked boundary nodes: their ghost nodes read
    min(v, level), v the node's value and ``level`` (< 0) the outside's depth in V's
    units. ``lo_mask`` / ``hi_mask``: bool arrays of the values' shape with 1 along the
    padded axis (the first / last node's face), or None.

    Why not the axis's own extrapolation there: extrapolating away from zero feeds the
    node's descent back into it through the outflow (V ran away to -170 within one second
    on a 1-D transport: sound, but it wrecks the gradients near the face).
    """
    def padded(values, width: int, axis: int):
        p = pad(values, width, axis)
        n = values.shape[axis]
        m = p.shape[axis]
        left, right = take(p, 0, width, axis), take(p, m - width, m, axis)
        lv = jnp.asarray(level, values.dtype)
        if lo_mask is not None:
            left = jnp.where(lo_mask, jnp.minimum(take(values, 0, 1, axis), lv), left)
        if hi_mask is not None:
            right = jnp.where(hi_mask, jnp.minimum(take(values, n - 1, n, axis), lv), right)
        return jnp.concatenate([left, values, right], axis)

    return padded


BOUNDARY_CONDITIONS = {
    "periodic": periodic,
    "extrapolate": extrapolate,
    "extrapolate_away_from_zero": extrapolate_away_from_zero,
}
"""The boundary conditions by name (``SolverSettings.boundary``): each ``pad(values, width, axis)``."""
