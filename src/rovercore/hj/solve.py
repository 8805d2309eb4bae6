"""Time integration of the HJ PDE: TVD Runge-Kutta, CFL step, BRS/BRT modes, saving.

The PDE is dV/dt + H(x, t, grad V) = 0, solved from ``times[0]`` (where the initial
values hold) through the requested output times; a decreasing time sequence solves
backward in time (the usual reachability setting, e.g. times = (0, -T)).

Modes
-----
* ``"brs"``: the plain PDE (backward reachable *set*).
* ``"brt"``: the backward reachable *tube*, min{dV/dt + H, l - V} = 0. For a
  time-varying Hamiltonian it is solved as that variational inequality: V <- min(V, l)
  after every step, l the initial values. For a time-invariant one the update is
  instead restricted so that V never increases in the direction of integration
  (min(H_num, 0) on the signed numerical Hamiltonian), the same tube there. The
  restricted form is *not* the tube of a time-varying problem: it is the tube of the
  system allowed to stop at any time (x' = 0 joins the inputs), so the state can wait
  for a later, larger error box; on x' = -(x + e), |e| <= 2t, T = 1 s it reaches from
  x > 0.62 instead of x > e - 2 = 0.718. (``hj_reachability``'s
  ``backwards_reachable_tube`` is that restricted form.)
* ``obstacle`` (either mode): after every step V <- max(V, obstacle), so states with
  obstacle > 0 can never be entered on the way (reach-avoid).

Implementation notes (why it is fast): each axis is padded once and its WENO
stencil is a handful of whole-array slices; the Hamiltonian's coefficients (drift,
control bounds) and alpha are computed once when the Hamiltonian is time invariant,
and so is the CFL step; the time loop is one ``lax.while_loop`` per output interval,
compiled once for all parameter values.

Merged layout: XLA's CPU backend vectorises a fused loop along the last axis only and runs
the remainder of that axis (76 = 9 * 8 + 4 float32 lanes) one node at a time, which cost a
third of a 76^3 WENO5 stage. With a time-invariant Hamiltonian on 3 or more axes the loop
therefore carries V, the coefficients and alpha with the last axis widened by the ghost
width on each side and merged with the axis before it (``_MergedLayout``); the stencils are
the same functions (``upwind.STENCILS``) on other slices, so the answer is the same to float32
rounding (``SolverSettings.layout="grid"`` turns it off).
"""

from __future__ import annotations

import contextlib
import functools
import math
from dataclasses import dataclass, replace
from typing import Any, Sequence

import jax
import jax.numpy as jnp
import numpy as np
from tqdm.auto import tqdm

from ..grid import Grid
from ..value import ValueFunction
from . import boundary as bc
from .hamiltonian import Hamiltonian, global_alpha, lax_friedrichs
from .upwind import MIN_NODES, SCHEMES, STENCIL_WIDTH, STENCILS

__all__ = ["SolverSettings", "ACCURACY", "solve_values", "advance", "tube_form", "FailureBoundary", "FixedTerms"]

ACCURACY = {
    "low": ("first_order", 1),
    "medium": ("eno2", 2),
    "high": ("weno3", 3),
    "very_high": ("weno5", 3),
}
"""The accuracy presets of ``solve`` and ``SolverSettings.with_accuracy``: name -> (upwind scheme,
TVD Runge-Kutta order)."""


@dataclass(frozen=True)
class SolverSettings:
    """Numerical choices of a solve (all static).

    Args:
        upwind: "first_order", "eno2", "weno3" or "weno5".
        rk_order: TVD Runge-Kutta order 1, 2 or 3.
        cfl: CFL number (default 0.75).
        dissipation: "local" (alpha_i(x, t) at each node, as supplied) or "global"
            (the grid-wide maximum of alpha_i).
        boundary: per-axis boundary condition names, or None for the defaults
            (periodic on periodic axes, extrapolate_away_from_zero elsewhere).
        mode: "brt" or "brs".
        dtype: "float32" (default) or "float64" (needs jax_enable_x64).
        max_step: largest time step (s). None: unlimited for time-invariant
            Hamiltonians; 1/50 of the whole solve's span for time-varying ones, whose
            coefficients can switch on between steps (the CFL step is then also checked
            at the end of the step). (Of the span, not of each output interval: the step
            count must not grow with the number of saved slices.)
        max_principle: keep each step's new value of a node within the min and max of
            the old values over its 3^n neighbourhood. Under the CFL condition a
            characteristic moves less than one cell per step, so the exact solution
            obeys this bound; the high-order stencils (ENO2 and up) can break it where
            the Hamiltonian jumps between neighbouring nodes (a table control set that
            switches from "turn left" to "turn right"), and there the broken bound can feed
            on itself (V falls exponentially). Off by default: at smooth extrema it clips
            the true O(dx^2) overshoot of every step, which makes the error there first order.
        layout: how a step lays out its arrays (the answer is the same, to float32 rounding):
            "auto" (default) uses the merged layout (module docstring) where it applies (3 or
            more axes, a time-invariant Hamiltonian whose coefficients are node arrays, no
            max_principle) and the grid's own layout otherwise; "grid" always the latter.
    """

    upwind: str = "weno5"
    rk_order: int = 3
    cfl: float = 0.75
    dissipation: str = "local"
    boundary: tuple[str, ...] | None = None
    mode: str = "brt"
    dtype: str = "float32"
    max_step: float | None = None
    max_principle: bool = False
    layout: str = "auto"

    @classmethod
    def with_accuracy(cls, accuracy: str = "very_high", **kwargs) -> "SolverSettings":
        """Settings with the upwind scheme and Runge-Kutta order of an ``ACCURACY`` preset
        ("low", "medium", "high", "very_high"); ``kwargs`` set the other fields."""
        if accuracy not in ACCURACY:
            raise ValueError(f"accuracy must be one of {sorted(ACCURACY)}, got {accuracy!r}")
        upwind, rk = ACCURACY[accuracy]
        return cls(upwind=upwind, rk_order=rk, **kwargs)

    def validate(self, grid: Grid) -> None:
        """A ValueError naming the bad setting unless these settings can solve on ``grid``
        (known names, enough nodes per axis for the stencil, boundaries matching its periodic axes)."""
        if self.upwind not in SCHEMES:
            raise ValueError(f"upwind scheme must be one of {sorted(SCHEMES)}, got {self.upwind!r}")
        if self.rk_order not in (1, 2, 3):
            raise ValueError(f"rk_order must be 1, 2 or 3, got {self.rk_order}")
        if not (0.0 < self.cfl <= 1.0):
            raise ValueError(f"cfl must be in (0, 1], got {self.cfl}")
        if self.dissipation not in ("local", "global"):
            raise ValueError(f"dissipation must be 'local' or 'global', got {self.dissipation!r}")
        if self.mode not in ("brt", "brs"):
            raise ValueError(f"mode must be 'brt' or 'brs', got {self.mode!r}")
        if self.max_step is not None and not (self.max_step > 0 and math.isfinite(self.max_step)):
            raise ValueError(f"max_step must be a positive finite time (s), got {self.max_step}")
        if self.layout not in ("auto", "grid"):
            raise ValueError(f"layout must be 'auto' or 'grid', got {self.layout!r}")
        if self.dtype not in ("float32", "float64"):
            raise ValueError(f"dtype must be 'float32' or 'float64', got {self.dtype!r}")
        if self.dtype == "float64" and not jax.config.jax_enable_x64:
            raise ValueError("dtype='float64' needs 64-bit JAX: call "
                             "jax.config.update('jax_enable_x64', True) first")
        need = MIN_NODES[self.upwind]
        for i, n in enumerate(grid.shape):
            if n < need:
                raise ValueError(f"grid axis {i} has {n} nodes; the {self.upwind} scheme needs >= {need}")
        if self.boundary is not None:
            if len(self.boundary) != grid.ndim:
                raise ValueError(f"boundary needs one condition per axis ({grid.ndim}), got {self.boundary}")
            for i, b in enumerate(self.boundary):
                if b not in bc.BOUNDARY_CONDITIONS:
                    raise ValueError(f"boundary {b!r} on axis {i}: use one of {sorted(bc.BOUNDARY_CONDITIONS)}")
                if (b == "periodic") != grid.is_periodic(i):
                    raise ValueError(f"axis {i}: boundary {b!r} disagrees with the grid's periodic_dims "
                                     f"{grid.periodic_dims}")

    def boundaries(self, grid: Grid):
        """The boundary-condition functions (``hj.boundary``), one per axis of ``grid``."""
        if self.boundary is None:
            names = tuple("periodic" if grid.is_periodic(i) else "extrapolate_away_from_zero"
                          for i in range(grid.ndim))
        else:
            names = self.boundary
        return tuple(bc.BOUNDARY_CONDITIONS[b] for b in names)

    def describe(self) -> dict:
        """The settings as JSON for reports."""
        return {"upwind": self.upwind, "time_integrator": f"TVD-RK{self.rk_order}", "cfl": self.cfl,
                "dissipation": f"{self.dissipation} Lax-Friedrichs", "mode": self.mode, "dtype": self.dtype,
                "boundary": list(self.boundary) if self.boundary else "periodic / extrapolate_away_from_zero",
                "max_principle": "each step within the old 3^n-neighbourhood min/max" if self.max_principle
                else "off"}


# --------------------------------------------------------------------------- core
@dataclass(frozen=True)
class FixedTerms:
    """What a solve computes once, before its time loop, and ``advance`` reuses at every step.

    ``time_invariant`` (``FixedTerms.every_term``): all of the numerical Hamiltonian's terms
    are fixed: ``coeffs`` (``Hamiltonian.coefficients`` at every node), ``alpha`` (per axis,
    the dissipation (*grid.shape), value units per state unit) and ``max_step`` (the CFL
    step, s). Otherwise (``FixedTerms.state_only``) only ``pre`` (``Hamiltonian.precompute``:
    the state-only part, or None); the rest is recomputed at each stage's time.
    """

    coeffs: Any = None
    alpha: Any = None
    max_step: Any = None
    pre: Any = None
    time_invariant: bool = False
    merged: Any = None
    """(coeffs, alpha) in the solve's merged layout (module docstring), when it uses one (else None)."""

    @classmethod
    def every_term(cls, coeffs, alpha, max_step) -> "FixedTerms":
        """The terms of a time-invariant Hamiltonian, computed once for the whole solve."""
        return cls(coeffs, alpha, max_step, None, True)

    @classmethod
    def state_only(cls, pre) -> "FixedTerms":
        """Only the state-only precomputation ``pre`` of a time-varying Hamiltonian."""
        return cls(pre=pre)


def tube_form(settings: SolverSettings, time_invariant: bool) -> str | None:
    """How a solve under these settings forms the BRT (see the module docstring)."""
    if settings.mode != "brt":
        return None
    if time_invariant:
        return "min(H, 0): V never increases (the tube, for a time-invariant Hamiltonian)"
    return "variational inequality: V <- min(V, l) after every step (time-varying Hamiltonian)"


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class FailureBoundary:
    """Boundary nodes outside which the grid's complement is failure (the ghost nodes of
    ``boundary.failure_ghosts``); built by ``verification.outside_failure``.

    Attributes:
        mask: (*grid.shape) bool; entries off the non-periodic faces are ignored.
        level: the outside's value (< 0, V's units): ghost nodes read min(node, level).
    """

    mask: object
    level: object


def _held_faces(grid: Grid, fb: "FailureBoundary | None"):
    """Per axis (lo face mask, hi face mask, level) of a FailureBoundary, or None."""
    if fb is None:
        return None
    mask = jnp.asarray(fb.mask, bool)
    faces = []
    for axis, n in enumerate(grid.shape):
        if grid.is_periodic(axis):
            faces.append(None)
        else:
            faces.append((jax.lax.slice_in_dim(mask, 0, 1, axis=axis), jax.lax.slice_in_dim(mask, n - 1, n, axis=axis),
                          fb.level))
    return tuple(faces)


def _dvdt(settings: SolverSettings, grid: Grid, ham: Hamiltonian, coeffs, alpha, values, direction,
          restrict: bool, faces=None):
    """Time derivative of V from the numerical Hamiltonian (one Euler stage); ``restrict``:
    the BRT's min(H, 0) form; ``faces``: ``_held_faces`` (failure beyond those nodes)."""
    scheme = SCHEMES[settings.upwind]
    left, right = [], []
    for axis, (dx, pad) in enumerate(zip(grid.spacing, settings.boundaries(grid))):
        if faces is not None and faces[axis] is not None:
            pad = bc.failure_ghosts(pad, *faces[axis])
        l, r = scheme(values, dx, axis, pad)
        left.append(l)
        right.append(r)
    hnum = lax_friedrichs(lambda p: ham.value(coeffs, p, ham.params), left, right, alpha, direction)
    # hnum is the LF flux of the signed Hamiltonian; direction * hnum is the rate of
    # change of V per unit of |t| integrated, whose sign the BRT restricts.
    rate = direction * hnum
    if restrict:
        rate = jnp.minimum(rate, 0.0)
    return -rate


@dataclass(frozen=True)
class _MergedLayout:
    """The merged layout of a grid of shape (*lead, m, n) for a scheme of ghost width g.

    A node array becomes (*lead, L), L = m W - 2g, W = n + 2g: the last axis is widened by
    g columns each side (the last axis's ghosts while a stage reads them, unused otherwise)
    and merged with the one before it; state entry u is merged position u + g. A shift
    along the last axis is then an offset of 1 and along the one before it an offset of W,
    so every stencil is still a static slice, and XLA's vectorised loop runs over L entries
    (8 float32 lanes) instead of n, whose remainder (76 = 9 * 8 + 4) it runs one node at
    a time: about a third of a 76^3 stage went to that scalar tail.
    """

    shape: tuple
    width: int

    @property
    def padded(self) -> int:
        return self.shape[-1] + 2 * self.width

    @property
    def length(self) -> int:
        return self.shape[-2] * self.padded - 2 * self.width

    def to_state(self, a):
        """(..., *shape) -> (..., *lead, L); the extra columns repeat the edge nodes."""
        g = self.width
        a = jnp.asarray(a)
        a = jnp.pad(a, [(0, 0)] * (a.ndim - 1) + [(g, g)], mode="edge")
        a = a.reshape(a.shape[:-2] + (self.shape[-2] * self.padded,))
        return a[..., g:g + self.length]

    def to_grid(self, s):
        """(*lead, L) -> (*shape): the node values of a merged array."""
        # node (j, i) of the last two axes is entry j W + i; slices, not a padded copy, so XLA
        # fuses this into the stage's padding
        m, n, w = self.shape[-2], self.shape[-1], self.padded
        rows = s[..., :(m - 1) * w].reshape(s.shape[:-1] + (m - 1, w))[..., :n]
        return jnp.concatenate([rows, s[..., None, (m - 1) * w:(m - 1) * w + n]], axis=-2)


_VECTOR_BYTES = 32  # the 256-bit vectors XLA's CPU backend targets (8 float32 lanes)


def _merged_layout(settings: SolverSettings, grid: Grid, ham: Hamiltonian, fixed):
    """The ``_MergedLayout`` a solve under these settings uses, or None (the grid's layout).

    Only for time-invariant terms (they are converted once) on 3 or more axes without the
    limiter, where the last axis's remainder costs more than the widening (not when its
    length is a multiple of 8, say), and only where every coefficient is a node array
    (trailing shape the grid's, not also readable as (*grid, k) on a cubic grid) or a single
    number, and the Hamiltonian returns H at every node of the merged arrays: anything else
    keeps the grid's layout, which is always right.
    """
    if settings.layout != "auto" or grid.ndim < 3 or settings.max_principle or fixed is None \
            or not fixed.time_invariant:
        return None
    nd = grid.ndim
    n, g = grid.shape[-1], STENCIL_WIDTH[settings.upwind]
    lanes = _VECTOR_BYTES // jnp.dtype(settings.dtype).itemsize
    # A row costs about one vector iteration per `lanes` nodes plus one scalar one per node
    # of the remainder; merged rows are longer by 2g but have no remainder.
    if -(-(n + 2 * g) // lanes) >= n // lanes + n % lanes:
        return None
    for leaf in jax.tree_util.tree_leaves(fixed.coeffs):
        shape = tuple(np.shape(leaf))
        if int(np.prod(shape)) == 1:
            continue
        if shape[-nd:] != grid.shape or shape[-nd - 1:-1] == grid.shape:
            return None
    lay = _MergedLayout(grid.shape, g)
    try:
        coeffs, alpha = _merge_terms(lay, grid, fixed.coeffs, fixed.alpha)
        p = tuple(jax.ShapeDtypeStruct(grid.shape[:-2] + (lay.length,), a.dtype) for a in alpha)
        out = jax.eval_shape(lambda c, p: ham.value(c, p, ham.params), coeffs, p)
    except (TypeError, ValueError):
        return None
    return lay if tuple(out.shape) == p[0].shape else None


def _merge_terms(lay: _MergedLayout, grid: Grid, coeffs, alpha):
    """Coefficients and alpha in the merged layout (single numbers stay as they are)."""
    def merged(leaf):
        return leaf if int(np.prod(np.shape(leaf))) == 1 else lay.to_state(leaf)
    alpha = tuple(lay.to_state(jnp.broadcast_to(a, grid.shape)) for a in alpha)
    return jax.tree_util.tree_map(merged, coeffs), alpha


def _dvdt_merged(settings: SolverSettings, grid: Grid, lay: _MergedLayout, ham: Hamiltonian, coeffs, alpha,
                 state, direction, restrict: bool, faces=None):
    """``_dvdt`` on a state (*lead, L) in the merged layout ``lay`` (coefficients and alpha too).

    The same stencils (``upwind.STENCILS``), boundary conditions and flux as ``_dvdt``; only
    the slices differ. The last axis is padded on the node values, every other axis on that
    widened array (whose extra columns it pads too, unread)."""
    g, W, L = lay.width, lay.padded, lay.length
    nd = grid.ndim
    last, mid = nd - 1, nd - 2
    stencil = STENCILS[settings.upwind]
    pads = list(settings.boundaries(grid))
    if faces is not None:
        for axis, face in enumerate(faces):
            if face is None:
                continue
            lo, hi, level = face
            if axis != last:  # the face masks of the widened array: the extra columns never fail
                widen = [(0, 0)] * (nd - 1) + [(g, g)]
                lo, hi = jnp.pad(lo, widen), jnp.pad(hi, widen)
            pads[axis] = bc.failure_ghosts(pads[axis], lo, hi, level)
    wide = pads[last](lay.to_grid(state), g, last)  # (*lead, m, W)
    lead, m = grid.shape[:-2], grid.shape[-2]
    left, right = [], []
    for axis, dx in enumerate(grid.spacing):
        inv = 1.0 / dx
        if axis == last:
            p = wide.reshape(lead + (m * W,))
            d = (p[..., 1:] - p[..., :-1]) * inv
            s = [d[..., k:k + L] for k in range(2 * g)]
        elif axis == mid:
            p = pads[axis](wide, g, axis).reshape(lead + ((m + 2 * g) * W,))
            d = (p[..., W:] - p[..., :-W]) * inv
            s = [d[..., g + k * W:g + k * W + L] for k in range(2 * g)]
        else:
            p = pads[axis](wide, g, axis)
            n = grid.shape[axis]
            p = p.reshape(p.shape[:-2] + (m * W,))
            d = (bc.take(p, 1, n + 2 * g, axis) - bc.take(p, 0, n + 2 * g - 1, axis)) * inv
            s = [bc.take(d, k, n + k, axis)[..., g:g + L] for k in range(2 * g)]
        l, r = stencil(s)
        left.append(l)
        right.append(r)
    hnum = lax_friedrichs(lambda p: ham.value(coeffs, p, ham.params), left, right, alpha, direction)
    rate = direction * hnum
    if restrict:
        rate = jnp.minimum(rate, 0.0)
    return -rate


def _alpha(settings, ham, coeffs):
    alpha = tuple(jnp.abs(a) for a in ham.dissipation(coeffs, ham.params))
    if settings.dissipation == "global":
        alpha = global_alpha(alpha)
    return alpha


def _max_step(grid: Grid, alpha, cfl):
    rate = 0.0
    for a, dx in zip(alpha, grid.spacing):
        rate = rate + a / dx
    rate = jnp.max(rate)
    # A Hamiltonian with zero alpha everywhere does not move V: any step is stable.
    return jnp.where(rate > 0, cfl / jnp.maximum(rate, 1e-30), jnp.inf)


def neighbourhood_extrema(grid: Grid, v):
    """(min, max) of v over each node's 3^n neighbourhood (periodic axes wrap; at a bounded
    axis's ends the neighbourhood is cut). Separable: one pass per axis."""
    lo, hi = v, v
    for axis in range(grid.ndim):
        def shifted(a):
            if grid.is_periodic(axis):
                return jnp.roll(a, 1, axis), jnp.roll(a, -1, axis)
            pad = [(0, 0)] * a.ndim
            pad[axis] = (1, 1)
            ap = jnp.pad(a, pad, mode="edge")
            n = a.shape[axis]
            return jax.lax.slice_in_dim(ap, 0, n, axis=axis), jax.lax.slice_in_dim(ap, 2, n + 2, axis=axis)

        a, b = shifted(lo)
        lo = jnp.minimum(lo, jnp.minimum(a, b))
        a, b = shifted(hi)
        hi = jnp.maximum(hi, jnp.maximum(a, b))
    return lo, hi


def advance(settings: SolverSettings, grid: Grid, ham: Hamiltonian, x, values, t0, t1,
            obstacle=None, fixed=None, progress: bool = False, span=None, target=None,
            failure_boundary=None):
    """Integrate V from t0 to t1 (t1 < t0 integrates backward). Traceable.

    ``target``: l of the BRT's variational inequality (V <- min(V, l) after every step),
    given for time-varying Hamiltonians in "brt" mode; without it "brt" restricts the rate.
    ``fixed``: the ``FixedTerms`` precomputed by the caller (all terms for a time-invariant
    Hamiltonian, the state-only ``pre`` otherwise), or None (everything computed at every
    stage); ``progress`` reports each step to the open progress bar.
    ``span``: the whole solve's |T| when [t0, t1] is one of its output intervals (sets the
    default step cap of time-varying Hamiltonians; default |t1 - t0|).
    ``failure_boundary``: a FailureBoundary (see ``solve``) or None.
    """
    faces = _held_faces(grid, failure_boundary)
    direction = jnp.sign(t1 - t0).astype(values.dtype)
    rk = settings.rk_order

    invariant = fixed is not None and fixed.time_invariant
    pre = None if fixed is None else fixed.pre

    def terms(t):
        if invariant:
            return fixed.coeffs, fixed.alpha, fixed.max_step
        coeffs = ham.coefficients(t, x, ham.params, pre)
        alpha = _alpha(settings, ham, coeffs)
        return coeffs, alpha, _max_step(grid, alpha, settings.cfl)

    restrict = settings.mode == "brt" and target is None
    lay = _merged_layout(settings, grid, ham, fixed)
    if lay is not None:
        # the loop carries merged arrays (module docstring); every elementwise term with them
        merged = fixed.merged if fixed.merged is not None else _merge_terms(lay, grid, fixed.coeffs, fixed.alpha)
        values = lay.to_state(values)
        obstacle = None if obstacle is None else lay.to_state(obstacle)
        target = None if target is None else lay.to_state(target)

    def stage(t, v, h):
        if lay is not None:
            return v + h * direction * _dvdt_merged(settings, grid, lay, ham, *merged, v, direction, restrict, faces)
        coeffs, alpha, _ = terms(t)
        return v + h * direction * _dvdt(settings, grid, ham, coeffs, alpha, v, direction, restrict, faces)

    if settings.max_step is not None:
        cap = jnp.asarray(settings.max_step, values.dtype)
    elif not invariant:
        cap = (jnp.abs(t1 - t0) if span is None else jnp.asarray(span, values.dtype)) / 50.0
    else:
        cap = jnp.asarray(jnp.inf, values.dtype)

    def settle(raw, lo, hi):
        """The step's end values: the limiter, the tube's target and the obstacle applied
        to the RK result."""
        v = jnp.clip(raw, lo, hi) if settings.max_principle else raw
        v = v if target is None else jnp.minimum(v, target)
        return v if obstacle is None else jnp.maximum(v, obstacle)

    # The limiter's neighbourhood extrema (concatenates along the axes) are computed from
    # the step's start values and applied at the start of the next iteration (and after
    # the loop): fused into the last RK stage they keep XLA's CPU backend from vectorising
    # that whole loop.
    def body(carry):
        t, raw, lo, hi, k = carry
        v = settle(raw, lo, hi)
        _, _, dt_max = terms(t)
        h = jnp.minimum(jnp.minimum(dt_max, cap), jnp.abs(t1 - t))  # step length, >= 0
        if not invariant:
            # time-varying: the CFL step must also hold at the end of the step
            _, _, dt_end = terms(t + direction * h)
            h = jnp.minimum(h, dt_end)
        t_next = t + direction * h
        # The last step lands exactly on t1 (no drift from accumulated rounding).
        t_next = jnp.where(h >= jnp.abs(t1 - t), t1, t_next)
        v1 = stage(t, v, h)
        if rk == 1:
            v_new = v1
        elif rk == 2:
            v2 = stage(t_next, v1, h)
            v_new = 0.5 * (v + v2)
        else:
            v2 = stage(t_next, v1, h)
            v_half = 0.75 * v + 0.25 * v2
            v3 = stage(t + direction * 0.5 * h, v_half, h)
            v_new = (1.0 / 3.0) * v + (2.0 / 3.0) * v3
        lo, hi = neighbourhood_extrema(grid, v) if settings.max_principle else (None, None)
        if progress:
            jax.debug.callback(_progress_hook, t_next)
        return t_next, v_new, lo, hi, k + 1

    def cond(carry):
        return jnp.abs(t1 - carry[0]) > 0

    t0 = jnp.asarray(t0, values.dtype)
    t1 = jnp.asarray(t1, values.dtype)
    bounds = (values, values) if settings.max_principle else (None, None)  # clip(values, values, values) = values
    _, raw, lo, hi, steps = jax.lax.while_loop(cond, body, (t0, values, *bounds, jnp.asarray(0, jnp.int32)))
    out = settle(raw, lo, hi)
    return (out if lay is None else lay.to_grid(out)), steps


@functools.partial(jax.jit, static_argnames=("settings", "grid", "progress"))
def solve_values(settings: SolverSettings, grid: Grid, ham: Hamiltonian, initial_values, times,
                 obstacle=None, progress: bool = False, failure_boundary=None):
    """Values at every time in ``times`` (shape (len(times), *grid.shape)) and the step count.

    Pure and jitted: the Hamiltonian's params and the times are traced, so new values
    reuse the compiled program, and ``jax.vmap`` over params works. ``failure_boundary``:
    see ``solve``.
    """
    dtype = jnp.dtype(settings.dtype)
    values = jnp.asarray(initial_values, dtype)
    times = jnp.asarray(times, dtype)
    x = grid.coordinates(dtype)
    pre = None if ham.precompute is None else ham.precompute(x, ham.params)
    if ham.time_invariant:
        coeffs = ham.coefficients(times[0], x, ham.params, pre)
        alpha = _alpha(settings, ham, coeffs)
        fixed = FixedTerms.every_term(coeffs, alpha, _max_step(grid, alpha, settings.cfl))
        lay = _merged_layout(settings, grid, ham, fixed)
        if lay is not None:  # converted once, not per output interval
            fixed = replace(fixed, merged=_merge_terms(lay, grid, coeffs, alpha))
    else:
        fixed = FixedTerms.state_only(pre)
    obst = None if obstacle is None else jnp.asarray(obstacle, dtype)
    if obst is not None:
        values = jnp.maximum(values, obst)
    # the tube of a time-varying Hamiltonian: the variational inequality (module docstring)
    target = values if settings.mode == "brt" and not ham.time_invariant else None

    def one_interval(carry, t_pair):
        v, steps = carry
        v, k = advance(settings, grid, ham, x, v, t_pair[0], t_pair[1], obst, fixed, progress,
                       span=jnp.abs(times[-1] - times[0]), target=target, failure_boundary=failure_boundary)
        return (v, steps + k), v

    pairs = jnp.stack([times[:-1], times[1:]], axis=-1)
    (_, steps), out = jax.lax.scan(one_interval, (values, jnp.asarray(0, jnp.int32)), pairs)
    return jnp.concatenate([values[None], out], axis=0), steps


def check_times(times) -> np.ndarray:
    t = np.asarray(times, dtype=float)
    if t.ndim != 1 or t.size < 2:
        raise ValueError(f"times must be a 1-D sequence of at least 2 times (the first is where the "
                         f"initial values hold), got shape {t.shape}")
    if not np.all(np.isfinite(t)):
        raise ValueError("times must be finite")
    d = np.diff(t)
    if not (np.all(d > 0) or np.all(d < 0)):
        raise ValueError(f"times must be strictly monotone (all increasing or all decreasing), got {t.tolist()}")
    return t


# The compiled solver calls one module-level hook (a static function, so opening a
# bar never recompiles); the hook forwards to whichever bar is open.
_ACTIVE_BARS: list = []


def _progress_hook(t) -> None:
    if _ACTIVE_BARS:
        _ACTIVE_BARS[-1](np.asarray(t))


@contextlib.contextmanager
def progress_bar(t0: float, t1: float, enabled: bool, desc: str = "HJ solve"):
    """A tqdm bar over |t - t0| that appears only for solves longer than ~2 s."""
    if not enabled:
        yield False
        return
    total = abs(t1 - t0)
    bar = tqdm(total=total, desc=desc, unit="s", delay=2.0, leave=False,
               bar_format="{desc}: {percentage:3.0f}%|{bar}| {n:.3f}/{total:.3f} s simulated "
                          "[{elapsed}<{remaining}]")

    def update(t):
        # Under vmap t is a batch; the slowest member sets the pace.
        done = float(np.min(np.abs(np.asarray(t, float) - t0)))
        bar.update(max(min(done, total) - bar.n, 0.0))

    _ACTIVE_BARS.append(update)
    try:
        yield True
    finally:
        _ACTIVE_BARS.remove(update)
        bar.close()


def solve(dynamics, grid: Grid, initial_values, times: Sequence[float], mode: str = "brt",
          accuracy: str = "very_high", *, obstacle=None, settings: SolverSettings | None = None,
          dtype: str = "float32", cfl: float = 0.75, dissipation: str = "local",
          max_principle: bool = False, progress: bool = True, failure_boundary=None):
    """Solve the HJ PDE and return a ValueFunction.

    Args:
        dynamics: a ``ControlAffineDynamics`` or a lower-level ``Hamiltonian``.
        grid: the Grid.
        initial_values: (*grid.shape) values at ``times[0]`` (e.g. l(x), l <= 0 failure).
        times: output times (s), starting where the initial values hold; decreasing
            (0, -1, ..., -T) solves backward in time.
        mode: "brt" (tube) or "brs" (set).
        accuracy: "low" (1st order + RK1), "medium" (ENO2 + RK2), "high" (WENO3 + RK3),
            "very_high" (WENO5 + RK3).
        obstacle: optional (*grid.shape) array; states with obstacle > 0 are avoided.
        settings: a full SolverSettings (overrides accuracy, mode, dtype, cfl, dissipation,
            max_principle).
        max_principle: bound each step by the old neighbourhood min/max (see SolverSettings;
            off by default: it clips smooth extrema to first order).
        progress: show a progress bar for solves longer than ~2 s.
        failure_boundary: optional FailureBoundary: boundary nodes of non-periodic axes
            beyond which the outside is failure (their ghost nodes get
            ``boundary.failure_ghosts`` instead of the axis's condition); verify() builds
            it for its default outside="failure" (``verification.outside_failure``).

    Returns:
        ValueFunction with values (len(times), *grid.shape).
    """
    if not isinstance(grid, Grid):
        raise TypeError(f"grid must be a rovercore.Grid, got {type(grid).__name__}")
    if settings is None:
        settings = SolverSettings.with_accuracy(accuracy, mode=mode, dtype=dtype, cfl=cfl,
                                                dissipation=dissipation, max_principle=max_principle)
    settings.validate(grid)
    t = check_times(times)
    ham = dynamics if isinstance(dynamics, Hamiltonian) else dynamics.hamiltonian(grid.ndim)
    v0 = check_grid_array(initial_values, grid, "initial_values")
    obst = None if obstacle is None else check_grid_array(obstacle, grid, "obstacle")
    fb = failure_boundary
    if fb is not None and (tuple(np.shape(fb.mask)) != grid.shape or np.shape(fb.level) != ()):
        raise ValueError(f"failure_boundary needs a mask of the grid's shape {grid.shape} and a scalar level, "
                         f"got {np.shape(fb.mask)} and {np.shape(fb.level)}")
    traced = isinstance(v0, jax.core.Tracer)
    with progress_bar(float(t[0]), float(t[-1]), progress and not traced) as on:
        values, steps = solve_values(settings, grid, ham, v0, t, obst, progress=bool(on), failure_boundary=fb)
        values = jax.block_until_ready(values)
    scheme = dict(settings.describe(), tube=tube_form(settings, bool(ham.time_invariant)))
    meta = {"grid": grid.describe(), "scheme": scheme, "accuracy": _accuracy_name(settings), "hamiltonian": ham.name,
            "time_invariant_hamiltonian": bool(ham.time_invariant), "steps": int(steps) if not traced else None,
            "obstacle": obstacle is not None,
            "failure_boundary_nodes": None if fb is None or traced else int(np.asarray(fb.mask).sum())}
    return ValueFunction(values, t, grid, meta)


def _accuracy_name(settings: SolverSettings) -> str:
    for name, (up, rk) in ACCURACY.items():
        if (up, rk) == (settings.upwind, settings.rk_order):
            return name
    return f"{settings.upwind}+RK{settings.rk_order}"


def check_grid_array(a, grid: Grid, name: str):
    if isinstance(a, jax.core.Tracer):
        if tuple(a.shape) != grid.shape:
            raise ValueError(f"{name} must have the grid's shape {grid.shape}, got {tuple(a.shape)}")
        return a
    arr = np.asarray(a)
    if arr.shape != grid.shape:
        raise ValueError(f"{name} must have the grid's shape {grid.shape}, got {arr.shape}")
    if not np.all(np.isfinite(arr)):
        bad = int((~np.isfinite(arr)).sum())
        raise ValueError(f"{name} has {bad} non-finite entries (NaN or inf); give finite values everywhere")
    return jnp.asarray(arr)
