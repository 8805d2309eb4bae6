"""One-sided (upwind) first derivatives: first order, ENO2, WENO3, WENO5.

Every scheme has one signature, ``scheme(values, spacing, axis, boundary) ->
(left, right)``: the left-biased (D^-) and right-biased (D^+) approximations of
dV/dx_axis at every node, each of the shape of ``values``. A scheme pads the array
once along ``axis`` and works with whole-array slices, so XLA fuses the stencil into
a few loops over the grid.

WENO weights are those of Jiang and Shu (1996) / Jiang and Peng (2000) with a fixed
epsilon of 1e-6 on the smoothness indicators, computed from divided differences.
"""

from __future__ import annotations

from typing import Callable

import jax.numpy as jnp

from .boundary import take

__all__ = ["first_order", "eno2", "weno3", "weno5", "SCHEMES", "STENCILS", "STENCIL_WIDTH"]

WENO_EPS = 1e-6


def _differences(values, spacing, axis, boundary, width):
    """Padded divided differences D_j = (v_{j+1} - v_j) / dx, length n + 2 width - 1."""
    v = boundary(values, width, axis)
    m = v.shape[axis]
    return (take(v, 1, m, axis) - take(v, 0, m - 1, axis)) * (1.0 / spacing), v


def _apply(stencil, width, values, spacing, axis, boundary):
    """A scheme on whole arrays: pad once, take the 2 ``width`` shifted first differences
    D_{i-width} ... D_{i+width-1} as slices, and combine them node by node."""
    n = values.shape[axis]
    d, _ = _differences(values, spacing, axis, boundary, width)
    return stencil([take(d, k, n + k, axis) for k in range(2 * width)])


def _first_order_stencil(s):
    """(D^-, D^+) from the first differences ``s`` = [D_{i-1}, D_i] (``STENCIL_WIDTH`` 1)."""
    return s[0], s[1]


def first_order(values, spacing, axis, boundary):
    """(D^-, D^+) of ``values`` (*shape) along ``axis`` at node spacing ``spacing`` (state units):
    the one-sided first differences, first order; ``boundary`` pads the axis (``hj.boundary``)."""
    return _apply(_first_order_stencil, 1, values, spacing, axis, boundary)


def _minmod_select(a, b):
    """The one of a, b with the smaller magnitude (ENO stencil choice)."""
    return jnp.where(jnp.abs(a) <= jnp.abs(b), a, b)


def _eno2_stencil(s):
    """(D^-, D^+) from ``s`` = [D_{i-2}, ..., D_{i+1}]: each side adds half the second
    difference of smaller magnitude to its first difference."""
    dm, dc, dp, dpp = s
    # Second differences (times dx) centred at i-1, i, i+1.
    s_left, s_mid, s_right = dc - dm, dp - dc, dpp - dp
    left = dc + 0.5 * _minmod_select(s_left, s_mid)
    right = dp - 0.5 * _minmod_select(s_mid, s_right)
    return left, right


def eno2(values, spacing, axis, boundary):
    """(D^-, D^+) of ``values`` (*shape) along ``axis``, second-order ENO: each side adds half
    the second difference of smaller magnitude to its first difference."""
    return _apply(_eno2_stencil, 2, values, spacing, axis, boundary)


def _weno3_combine(v1, v2, v3):
    p0 = 0.5 * (3.0 * v2 - v1)
    p1 = 0.5 * (v2 + v3)
    a0 = (1.0 / 3.0) / jnp.square(jnp.square(v2 - v1) + WENO_EPS)
    a1 = (2.0 / 3.0) / jnp.square(jnp.square(v3 - v2) + WENO_EPS)
    return (a0 * p0 + a1 * p1) / (a0 + a1)


def _weno3_stencil(s):
    """(D^-, D^+) from ``s`` = [D_{i-2}, ..., D_{i+1}]: two two-point stencils per side."""
    # Left derivative at i uses D^-_{i-1}, D^-_i, D^+_i = s0, s1, s2; right mirrors: s3, s2, s1.
    return _weno3_combine(s[0], s[1], s[2]), _weno3_combine(s[3], s[2], s[1])


def weno3(values, spacing, axis, boundary):
    """(D^-, D^+) of ``values`` (*shape) along ``axis``, third-order WENO: two two-point
    stencils per side blended by Jiang-Shu smoothness weights."""
    return _apply(_weno3_stencil, 2, values, spacing, axis, boundary)


def _weno5_correction(a, b, c, d):
    """Shu's WENO5 correction from four second differences (weights of Jiang and Shu).

    IS_k here is 12x the Jiang-Shu smoothness indicator, so epsilon is scaled by 12 to
    keep the weights identical to the textbook (and hj_reachability) form.
    """
    eps = 12.0 * WENO_EPS
    is0 = 13.0 * jnp.square(a - b) + 3.0 * jnp.square(a - 3.0 * b)
    is1 = 13.0 * jnp.square(b - c) + 3.0 * jnp.square(b + c)
    is2 = 13.0 * jnp.square(c - d) + 3.0 * jnp.square(3.0 * c - d)
    a0 = 1.0 / jnp.square(eps + is0)
    a1 = 6.0 / jnp.square(eps + is1)
    a2 = 3.0 / jnp.square(eps + is2)
    inv = 1.0 / (a0 + a1 + a2)
    return (1.0 / 3.0) * (a0 * inv) * (a - 2.0 * b + c) + (1.0 / 6.0) * (a2 * inv - 0.5) * (b - 2.0 * c + d)


def _weno5_stencil(s):
    """(D^-, D^+) from ``s`` = [D_{i-3}, ..., D_{i+2}] (the first differences around node i)."""
    q = [s[k + 1] - s[k] for k in range(5)]  # second differences centred at i-2 ... i+2
    central = (1.0 / 12.0) * (-s[1] + 7.0 * s[2] + 7.0 * s[3] - s[4])
    left = central - _weno5_correction(q[0], q[1], q[2], q[3])
    right = central + _weno5_correction(q[4], q[3], q[2], q[1])
    return left, right


def weno5(values, spacing, axis, boundary):
    """WENO5 in Shu's form: a fourth-order central part shared by both sides plus a
    one-sided correction (algebraically the Jiang-Peng scheme, fewer operations)."""
    return _apply(_weno5_stencil, 3, values, spacing, axis, boundary)


SCHEMES: dict[str, Callable] = {
    "first_order": first_order,
    "eno2": eno2,
    "weno3": weno3,
    "weno5": weno5,
}
"""The upwind schemes by name (``SolverSettings.upwind``), each ``scheme(values, spacing, axis,
boundary) -> (left, right)``."""

STENCILS: dict[str, Callable] = {
    "first_order": _first_order_stencil,
    "eno2": _eno2_stencil,
    "weno3": _weno3_stencil,
    "weno5": _weno5_stencil,
}
"""The node-by-node arithmetic of each scheme, ``stencil(s) -> (left, right)``: ``s`` the list of
the 2 w first differences D_{i-w} ... D_{i+w-1} around a node (w = ``STENCIL_WIDTH``), each an
array of any common shape. ``SCHEMES`` apply them to slices of one padded axis; the solver's
merged layout (``hj.solve``) applies the same functions to its own slices.
"""

STENCIL_WIDTH = {"first_order": 1, "eno2": 2, "weno3": 2, "weno5": 3}
"""Ghost nodes each scheme needs on either side of an axis."""
# Nodes needed per axis (the ghost width drives the minimum grid size).
MIN_NODES = {"first_order": 2, "eno2": 3, "weno3": 3, "weno5": 5}
