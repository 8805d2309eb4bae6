"""Sampled-data (zero-order hold) verification: the sampled loop as a continuous loop.

The controller samples x_hat_k = x(t_k) + e_k at instants t_k (t_0 the start of the run,
t_{k+1} - t_k <= Delta), |e_k| <= ebar(x(t_k), t_k), and holds u_k = clip(pi(x_hat_k)) over
[t_k, t_{k+1}). For t in [t_k, t_{k+1}) that is u(t) = clip(pi(x(t) + eps(t))) with the
*effective error*

    eps(t) = e_k + x(t_k) - x(t),   |x(t_k) - x(t)| <= Delta * sup |f| along the path,

so the sampled trajectory is a trajectory of the continuous loop that ``verify`` analyses,
under any bound ebar_eff(x, t) >= |eps(t)| whenever x(t) = x. ``SampledDataError`` is such a
bound (derivation, with which states are "involved" and why the grid's box suffices:
docs/concepts/sampled_data.md). It implements the state-dependent bound protocol of
``rovercore.state_error`` (``sup_box``, ``inf_box``, ``at``, ``domain``, ...), so control sets
take it node by node where they do so for state-dependent bounds, and as its global box
elsewhere (sound, looser).

``verify(..., controller_period=Delta)`` builds it from the user's bound and labels the answer
(``label``): never exact, the model and the period named.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import ControlAffineDynamics, check_controller_period
from .grid import Grid
from .interval import UnsupportedPrimitive, interval_bounds
from .perception import as_error, describe_error, error_bound, error_inf, error_sup
from .state_error import uncovered_axis

__all__ = ["SampledDataError", "check_period", "label", "MODEL"]

MODEL = ("sampled-data (zero-order hold, period {period:g} s): verified the continuous loop with the error "
         "inflated by the drift over one period (conservative)")
"""The label of a sampled-data verification (``format(period=...)``, the period in s)."""

# boxes per compiled enclosure call (the last chunk padded to the call's size)
_CHUNK = 1 << 13
# the global sup subdivides the domain into at most this many cells (a small box's enclosure is tighter)
_GLOBAL_CELLS = 4096
# the traced global box (``__call__`` inside compiled code) is held on this many pieces of [0, T]
_TIME_PIECES = 16
_TABLE_CELLS = 1024


def check_period(period, horizon) -> float:
    """The controller period Delta (s) as a float: finite, > 0 and at most the horizon T (s)."""
    if period is None:
        raise ValueError("controller_period must be a time in s (e.g. 0.05 for a 20 Hz camera), got None; a "
                         "sampled-data bound needs the controller's sampling period")
    d = check_controller_period(period)  # a real number, finite and > 0 (the one check the falsifiers use)
    if d > float(horizon) * (1.0 + 1e-9):
        raise ValueError(f"controller_period {d} s is longer than the horizon {horizon} s: the controller would "
                         "sample once and hold that control for the whole run; give a period <= the horizon (or a "
                         "longer horizon)")
    return d


def _down32(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    f = v.astype(np.float32)
    return np.where(f.astype(np.float64) > v, np.nextafter(f, np.float32(-np.inf)), f)


def _up32(v) -> np.ndarray:
    v = np.asarray(v, np.float64)
    f = v.astype(np.float32)
    return np.where(f.astype(np.float64) < v, np.nextafter(f, np.float32(np.inf)), f)


def _cells(lo, hi, count: int):
    """A regular subdivision of the box [lo, hi] (d,) into at most ``count`` boxes, (C, d) each."""
    d = len(lo)
    per = max(1, int(np.floor(count ** (1.0 / d) + 1e-9)))
    edges = [np.linspace(a, b, per + 1) for a, b in zip(lo, hi)]
    idx = np.stack(np.meshgrid(*[np.arange(per)] * d, indexing="ij"), -1).reshape(-1, d)
    return (np.stack([edges[i][idx[:, i]] for i in range(d)], -1),
            np.stack([edges[i][idx[:, i] + 1] for i in range(d)], -1))


@functools.partial(jax.jit, static_argnums=(1,))
def _speed_enclosure(dyn: ControlAffineDynamics, n: int, a, b):
    """sup |f_i| (B, n) over the boxes [a, b] (B, n + 1 + m + k) of (x, t, u, d): interval
    inclusion of f0(x, t) + G(x, t) u + Gd(x, t) d."""
    m = dyn.u_lo.shape[0]
    args = dyn._args()

    def f(z):
        x, t, u = z[:n], z[n], z[n + 1:n + 1 + m]
        out = dyn.f0(x, t, *args) + dyn.G(x, t, *args) @ u
        if dyn.Gd is not None:
            out = out + dyn.Gd(x, t, *args) @ z[n + 1 + m:]
        return jnp.asarray(out, jnp.float32)

    lo, hi = jax.vmap(lambda l, h: interval_bounds(f, l, h))(a, b)
    return jnp.maximum(jnp.abs(lo), jnp.abs(hi))


def _clipped_law(controller, u_lo, u_hi):
    return lambda xh: jnp.clip(jnp.atleast_1d(jnp.asarray(controller.one(xh), jnp.float32)), u_lo, u_hi)


@jax.jit
def _control_enclosure(controller, u_lo, u_hi, a, b):
    """(lo, hi) (B, m): interval inclusion of clip(pi(x_hat)) over the estimate boxes [a, b] (B, n)."""
    g = _clipped_law(controller, u_lo, u_hi)
    return jax.vmap(lambda l, h: interval_bounds(g, l, h))(a, b)


@jax.tree_util.register_dataclass
@dataclass(frozen=True)
class SampledDataError:
    """The effective error bound of a sampled-data loop, as a state-dependent bound.

    ebar_eff(x, t) bounds |e_k + x(t_k) - x(t)| for every sampled-data trajectory with
    x(t) = x (t_k <= t the last sample, t - t_k <= ``period``), while the trajectory is in
    the grid's box (before the verification's answer ends: ``docs/concepts/sampled_data.md``).
    Over a box B of states and forward times [t0, t1] (``sup_box``), with F_g the global
    speed bound (below) and t_a = max(0, t0 - period):

    1. F1 = sup |f(x, u, d, s)| over x in (B +- period F_g) cut to the box G+ (the grid's
       box plus one spacing on every non-periodic axis), u in the control limits, d in
       its box, s in [t_a, t1]: the states one hold visits are within period F_g of x(t);
    2. F2 = the same sup over B +- period F1 (the path stayed where |f| <= F1, so it moved
       at most period F1); F2 <= F1;
    3. with ``controller``: the held control u_k = clip(pi(x(t_k) + e_k)) lies in the interval
       inclusion U of clip(pi) over the estimates a sample can give (x(t_k) within
       period F2 of B in the grid's box, e_k within scale * base there), cut to the
       control limits; F3 = the sup of |f| over (B +- period F2) with u in U (<= F2);
       without a controller F3 = F2 (u in the control limits);
    4. ebar_eff <= scale * sup of ``base`` over (B +- period F3) cut to the grid's box
       (where the samples x(t_k) lie) and [t_a, t1], plus period F3.

    All sups are interval inclusions (``rovercore.interval``) or the base's own sound sups.
    F_g = sup |f| over G+ x [0, T] x controls x disturbances (the max over a subdivision of
    G+ into cells). A periodic axis is not cut: a box that crosses its seam takes the whole
    period (the dynamics are periodic there, as the grid identifies the states).

    Args:
        base: the perception error bound the controller's samples satisfy: a box
            (``BoxError``, ``GrowingBoxError``, a callable bound(t)) or a state-dependent
            bound (``rovercore.state_error``) whose domain covers the grid's box.
        dynamics: the ControlAffineDynamics (its control limits bound every held control).
        period: Delta, the longest time between two samples (s), 0 < Delta <= horizon.
        grid: the verification grid (its box is where the answer speaks of states).
        horizon: T (s); forward times are in [0, T].
        scale: multiplies the base bound (the drift term is the dynamics', it does not scale).
        controller: optional, the law pi (a ``Controller``: its ``one`` written in JAX with
            interval rules); the held controls are then bounded by its range (step 3), else
            by the control limits. A law with no interval inclusion falls back to the limits.

    ``at(x, t)`` (JAX) is scale * base(x, t) plus period times the exact max of |f(x, u, d, t)|
    over the control box (with a controller: u = clip(pi(x))) and the disturbance box at x
    itself: a value <= ``sup_box`` over any box holding x (0 outside the grid's box), for
    consumers that need a pointwise value. The sampled loop itself is simulated with ``base``
    and the zero-order hold (the falsifiers' ``controller_period``), not with this bound.
    """

    base: Any
    dynamics: Any
    period: float = field(metadata=dict(static=True))
    grid: Grid = field(metadata=dict(static=True))
    horizon: float = field(metadata=dict(static=True))
    scale: Any = 1.0
    controller: Any = None
    f_global: tuple = field(default=(), metadata=dict(static=True))
    table: tuple = field(default=(), metadata=dict(static=True))
    time_invariant: bool = field(default=True, metadata=dict(static=True))
    state_dependent: bool = field(default=True, metadata=dict(static=True))

    def __init__(self, base, dynamics, period, grid: Grid, horizon, scale=1.0, controller=None, f_global=(),
                 table=(), time_invariant: bool | None = None, state_dependent: bool = True):
        object.__setattr__(self, "state_dependent", True)
        object.__setattr__(self, "scale", scale)
        object.__setattr__(self, "controller", controller)
        if f_global:  # rebuilt from its leaves (inside compiled code): everything was checked and computed
            for k, v in (("base", base), ("dynamics", dynamics), ("period", period), ("grid", grid),
                         ("horizon", horizon), ("f_global", f_global), ("table", table),
                         ("time_invariant", bool(time_invariant))):
                object.__setattr__(self, k, v)
            return
        if not isinstance(dynamics, ControlAffineDynamics):
            raise TypeError(f"SampledDataError needs the ControlAffineDynamics of the loop, got {type(dynamics)}")
        if dynamics.u_lo is None or dynamics.u_hi is None:
            raise ValueError("SampledDataError: the dynamics need control limits u_lo, u_hi (the held controls)")
        if not isinstance(grid, Grid):
            raise TypeError(f"SampledDataError needs the verification Grid, got {type(grid)}")
        T = float(horizon)
        if not np.isfinite(T) or T <= 0:
            raise ValueError(f"SampledDataError: the horizon must be a positive, finite time in s, got {horizon}")
        if controller is not None and not callable(getattr(controller, "one", None)):
            raise TypeError(f"SampledDataError: controller must be a Controller (with one(x_hat)), got {type(controller)}")
        if isinstance(base, SampledDataError):
            raise ValueError("SampledDataError: the base bound is already a sampled-data bound; give the perception "
                             "error bound itself")
        base = as_error(base)
        n = grid.ndim
        if getattr(base, "state_dependent", False):
            if base.n != n:
                raise ValueError(f"SampledDataError: the base bound has {base.n} state components, the grid {n}")
            bad = uncovered_axis(base, grid)
            if bad is not None:
                i, a, b, g0, g1 = bad
                raise ValueError(f"SampledDataError: the base bound's domain [{a:.6g}, {b:.6g}] on axis {i} "
                                 f"does not cover the grid's [{g0:.6g}, {g1:.6g}], where the samples lie; "
                                 "give the bound on a domain that covers the grid")
        else:
            error_bound(base, 0.0, n)  # validates shape, finiteness and sign
            error_bound(base, T, n)
        d = check_period(period, T)
        object.__setattr__(self, "base", base)
        object.__setattr__(self, "dynamics", dynamics)
        object.__setattr__(self, "period", d)
        object.__setattr__(self, "grid", grid)
        object.__setattr__(self, "horizon", T)
        ti = bool(base.time_invariant) and dynamics.time_invariant(n)
        object.__setattr__(self, "time_invariant", ti)
        # F_g: the speed bound over the box the trajectories can be in while the answer speaks of them
        plo, phi = self._plus_box()
        if ti:
            clo, chi = _cells(plo, phi, _GLOBAL_CELLS)
            F = self._speed(clo, chi, 0.0, T).max(0)
        else:  # cells of (state, time)
            F = self._speed_tv(*_cells(np.append(plo, 0.0), np.append(phi, T), _GLOBAL_CELLS))
        object.__setattr__(self, "f_global", tuple(map(float, F)))
        object.__setattr__(self, "table", self._make_table())

    # ------------------------------------------------------------------ geometry
    @property
    def n(self) -> int:
        """The number of state components."""
        return self.grid.ndim

    @property
    def domain(self):
        """(lo, hi) (n,) each: the grid's box (periodic axes: their period)."""
        return np.asarray(self.grid.lo, float), np.asarray(self.grid.hi, float)

    def _periodic(self) -> np.ndarray:
        return np.array([self.grid.is_periodic(i) for i in range(self.n)])

    def _plus_box(self):
        """G+: the grid's box plus one spacing on every non-periodic axis (periodic: the period)."""
        lo, hi = self.domain
        pad = np.where(self._periodic(), 0.0, np.asarray(self.grid.spacing, float))
        return lo - pad, hi + pad

    def _grow(self, lo, hi, reach, region):
        """(B +- reach) cut to ``region`` on non-periodic axes, the whole period where it
        crosses a periodic seam; ``empty`` (B,) where the cut leaves nothing."""
        a, b = lo - reach, hi + reach
        glo, ghi = self.domain
        rlo, rhi = region
        per = self._periodic()
        for i in range(self.n):
            if per[i]:
                cross = (a[:, i] < glo[i]) | (b[:, i] > ghi[i])
                a[cross, i], b[cross, i] = glo[i], ghi[i]
        a = np.where(per, a, np.maximum(a, rlo))
        b = np.where(per, b, np.minimum(b, rhi))
        return a, b, np.any(a > b, axis=1)

    # ------------------------------------------------------------------ the two parts
    def _speed(self, lo, hi, t0, t1, u_lo=None, u_hi=None) -> np.ndarray:
        """A sound sup of |f| (B, n) over the state boxes [lo, hi] (B, n), forward times
        [t0, t1], the controls [u_lo, u_hi] (B, m) (default: the control limits) and the
        disturbance box."""
        dyn = self.dynamics
        B = len(lo)
        m = int(np.asarray(dyn.u_lo).shape[0])
        u_lo = np.broadcast_to(np.asarray(dyn.u_lo, float) if u_lo is None else u_lo, (B, m))
        u_hi = np.broadcast_to(np.asarray(dyn.u_hi, float) if u_hi is None else u_hi, (B, m))
        a = [lo, np.full((B, 1), t0), u_lo]
        b = [hi, np.full((B, 1), t1), u_hi]
        if dyn.Gd is not None:
            k = int(np.asarray(dyn.d_lo).shape[0])
            a.append(np.broadcast_to(np.asarray(dyn.d_lo, float), (B, k)))
            b.append(np.broadcast_to(np.asarray(dyn.d_hi, float), (B, k)))
        return self._speed_boxes(np.concatenate(a, 1), np.concatenate(b, 1))

    def _control_range(self, lo, hi):
        """(lo, hi) (B, m): the held controls for estimates in the boxes [lo, hi] (B, n): the
        interval inclusion of clip(pi) cut to the control limits; the limits where the law
        has no interval inclusion (``controls_note`` says which)."""
        dyn = self.dynamics
        u_lo, u_hi = np.asarray(dyn.u_lo, float), np.asarray(dyn.u_hi, float)
        B = len(lo)
        if self.controller is None:
            return np.broadcast_to(u_lo, (B, len(u_lo))), np.broadcast_to(u_hi, (B, len(u_hi)))
        size = min(_CHUNK, 1 << int(np.ceil(np.log2(max(B, 1)))))
        out_lo, out_hi = np.empty((B, len(u_lo))), np.empty((B, len(u_hi)))
        ulj, uhj = jnp.asarray(u_lo, jnp.float32), jnp.asarray(u_hi, jnp.float32)
        for s in range(0, B, size):
            aa, bb = lo[s:s + size], hi[s:s + size]
            k = len(aa)
            if k < size:
                aa = np.concatenate([aa, np.repeat(aa[-1:], size - k, 0)])
                bb = np.concatenate([bb, np.repeat(bb[-1:], size - k, 0)])
            a32, b32 = jnp.asarray(_down32(aa)), jnp.asarray(_up32(bb))
            try:
                try:
                    clo, chi = _control_enclosure(self.controller, ulj, uhj, a32, b32)
                except TypeError:  # a law that is no JAX pytree: the same inclusion, not compiled
                    g = _clipped_law(self.controller, ulj, uhj)
                    clo, chi = jax.vmap(lambda l, h: interval_bounds(g, l, h))(a32, b32)
            except UnsupportedPrimitive:
                return np.broadcast_to(u_lo, (B, len(u_lo))), np.broadcast_to(u_hi, (B, len(u_hi)))
            out_lo[s:s + k] = np.asarray(clo, float)[:k]
            out_hi[s:s + k] = np.asarray(chi, float)[:k]
        # NaN or unbounded ends (a law unbounded over a box) leave the limits; the clip bounds them anyway
        out_lo = np.where(np.isfinite(out_lo), np.maximum(out_lo, u_lo), u_lo)
        out_hi = np.where(np.isfinite(out_hi), np.minimum(out_hi, u_hi), u_hi)
        bad = out_lo > out_hi  # outward rounding cannot cross; a crossing would mean a wrong enclosure
        return np.where(bad, u_lo, out_lo), np.where(bad, u_hi, out_hi)

    def _speed_tv(self, clo, chi) -> np.ndarray:
        """The max over cells (C, n + 1) of (state, time) of the speed bound (n,)."""
        n, dyn = self.n, self.dynamics
        u_lo, u_hi = np.asarray(dyn.u_lo, float), np.asarray(dyn.u_hi, float)
        if dyn.Gd is not None:
            u_lo = np.concatenate([u_lo, np.asarray(dyn.d_lo, float)])
            u_hi = np.concatenate([u_hi, np.asarray(dyn.d_hi, float)])
        C = len(clo)
        a = np.concatenate([clo, np.broadcast_to(u_lo, (C, len(u_lo)))], 1)
        b = np.concatenate([chi, np.broadcast_to(u_hi, (C, len(u_hi)))], 1)
        return self._speed_boxes(a, b).max(0)

    def _speed_boxes(self, a, b) -> np.ndarray:
        n, B = self.n, len(a)
        size = min(_CHUNK, 1 << int(np.ceil(np.log2(max(B, 1)))))
        out = np.empty((B, n))
        for s in range(0, B, size):
            aa, bb = a[s:s + size], b[s:s + size]
            k = len(aa)
            if k < size:  # pad: one compiled shape per size
                aa = np.concatenate([aa, np.repeat(aa[-1:], size - k, 0)])
                bb = np.concatenate([bb, np.repeat(bb[-1:], size - k, 0)])
            try:
                v = _speed_enclosure(self.dynamics, n, jnp.asarray(_down32(aa)), jnp.asarray(_up32(bb)))
            except UnsupportedPrimitive as exc:
                raise ValueError(f"sampled-data verification bounds |f| over state boxes by interval inclusion of "
                                 f"the dynamics, which failed: {exc}") from exc
            out[s:s + k] = np.asarray(v, float)[:k]
        if not np.all(np.isfinite(out)):
            raise ValueError("sampled-data verification: the interval inclusion of |f| over a box of the grid is not "
                             "finite (dynamics unbounded there, e.g. a division or tan near a singularity?), so the "
                             "drift over one period has no bound; rewrite the dynamics or shrink the grid")
        return out

    def _base_sup(self, lo, hi, t0, t1) -> np.ndarray:
        """sup of the (unscaled) base bound over the boxes (B, n) and [t0, t1]; 0 for empty boxes."""
        B = len(lo)
        if not getattr(self.base, "state_dependent", False):
            return np.broadcast_to(error_sup(self.base, t0, t1, self.n), (B, self.n)).copy()
        a, b, empty = self._grow(lo, hi, 0.0, self.domain)
        out = np.zeros((B, self.n))
        keep = ~empty
        if keep.any():
            out[keep] = np.asarray(self.base.sup_box(a[keep], b[keep], t0, t1), float)
        return out

    def _check(self, lo, hi, t0, t1):
        n = self.n
        lo = np.array(np.atleast_2d(np.asarray(lo, float)))
        hi = np.array(np.atleast_2d(np.asarray(hi, float)))
        if lo.shape != hi.shape or lo.ndim != 2 or lo.shape[-1] != n:
            raise ValueError(f"state boxes must be (B, {n}) arrays lo and hi of one shape, got {lo.shape} and {hi.shape}")
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))) or np.any(lo > hi):
            raise ValueError("state boxes must be finite with lo <= hi")
        t0, t1 = float(t0), float(t1)
        T = self.horizon
        if not (np.isfinite(t0) and np.isfinite(t1)) or t1 < t0:
            raise ValueError(f"need a finite time interval t0 <= t1, got [{t0}, {t1}]")
        if t0 < -1e-9 * T or t1 > T * (1.0 + 1e-9):
            raise ValueError(f"the sampled-data bound is defined for forward times in [0, {T}] s (the horizon it was "
                             f"built for), got [{t0}, {t1}]")
        return lo, hi, max(t0, 0.0), min(t1, T)

    def _parts(self, lo, hi, t0, t1, law: bool = True):
        """(base part (unscaled), drift part), each (B, n), over the boxes and [t0, t1]; ``law``
        False: the held controls in the control limits (a drift that holds at every scale)."""
        d = self.period
        ta = max(0.0, t0 - d)
        plus = self._plus_box()
        # the states a box speaks for: those of G+ (beyond it no trajectory is still answered for)
        B0, B1, empty = self._grow(lo, hi, 0.0, plus)
        if empty.any():
            i = int(np.flatnonzero(empty)[0])
            raise ValueError(f"a state box [{lo[i].tolist()}, {hi[i].tolist()}] lies outside the sampled-data bound's "
                             f"box (the grid's box plus one spacing: [{plus[0].tolist()}, {plus[1].tolist()}])")
        Fg = np.asarray(self.f_global, float)
        a1, b1, _ = self._grow(B0, B1, d * Fg, plus)
        F1 = np.minimum(Fg, self._speed(a1, b1, ta, t1))
        a2, b2, _ = self._grow(B0, B1, d * F1, plus)
        F = np.minimum(F1, self._speed(a2, b2, ta, t1))
        if self.controller is not None and law:
            # the held control: the law's range over the estimates of the samples within period F of x(t)
            s = float(np.asarray(self.scale))
            eb = s * self._base_sup(B0 - d * F, B1 + d * F, ta, t1)
            xs_lo, xs_hi, _ = self._grow(B0, B1, d * F, self.domain)
            ulo, uhi = self._control_range(xs_lo - eb, xs_hi + eb)
            a3, b3, _ = self._grow(B0, B1, d * F, plus)
            F = np.minimum(F, self._speed(a3, b3, ta, t1, ulo, uhi))
        # the samples x(t_k): within period F of x(t), and in the grid's box
        return self._base_sup(B0 - d * F, B1 + d * F, ta, t1), d * F

    # ------------------------------------------------------------------ the protocol
    def sup_box(self, lo, hi, t0, t1) -> np.ndarray:
        """A sound upper bound (B, n) of the effective error over the state boxes [lo, hi]
        (B, n) and the forward times [t0, t1] (s); the parts of a box beyond the grid's box
        plus one spacing are states no answer speaks for (ValueError if nothing is left)."""
        lo, hi, t0, t1 = self._check(lo, hi, t0, t1)
        base, drift = self._parts(lo, hi, t0, t1)
        s = float(np.asarray(self.scale))
        return _up32(s * base + drift).astype(float)

    def inf_box(self, lo, hi, t0, t1) -> np.ndarray:
        """A sound lower bound (B, n), >= 0: scale times the base's inf over the boxes inside
        the grid's box (the drift term is >= 0), 0 for boxes that leave it (``at`` is 0 there)."""
        lo, hi, t0, t1 = self._check(lo, hi, t0, t1)
        s = float(np.asarray(self.scale))
        if not getattr(self.base, "state_dependent", False):
            return np.broadcast_to(s * error_inf(self.base, t0, t1, self.n), lo.shape).copy()
        glo, ghi = self.domain
        per = self._periodic()
        inside = np.all(per | ((lo >= glo) & (hi <= ghi)), axis=1)
        out = np.zeros(lo.shape)
        if inside.any():
            a, b, _ = self._grow(lo[inside], hi[inside], 0.0, self.domain)
            out[inside] = s * np.clip(np.asarray(self.base.inf_box(a, b, t0, t1), float), 0.0, None)
        return _down32(out).astype(float)

    def at(self, x, t):
        """scale * base(x, t) + period * max over u, d of |f(x, u, d, t)| (n,) at one state x
        (n,), forward time t (s), u in the control limits (with a controller: u = clip(pi(x)),
        the error-free sample's control); 0 outside the grid's box (JAX, traceable)."""
        x = jnp.asarray(x)
        dyn = self.dynamics
        args = dyn._args()
        lo, hi = (jnp.asarray(v, x.dtype) for v in self.domain)
        per = jnp.asarray(self._periodic())
        inside = jnp.all(per | ((x >= lo) & (x <= hi)))
        if getattr(self.base, "state_dependent", False):
            b = self.base.at(x, t)
        else:
            b = jnp.broadcast_to(jnp.asarray(self.base(t), x.dtype), x.shape)
        f0 = jnp.asarray(dyn.f0(x, t, *args), x.dtype)
        G = jnp.asarray(dyn.G(x, t, *args), x.dtype)
        u_lo, u_hi = jnp.asarray(dyn.u_lo, x.dtype), jnp.asarray(dyn.u_hi, x.dtype)
        if self.controller is not None:  # the control of the error-free sample at x: in every box's range
            u_lo = u_hi = jnp.clip(jnp.atleast_1d(jnp.asarray(self.controller.one(x), x.dtype)), u_lo, u_hi)
        top = f0 + jnp.sum(jnp.maximum(G * u_lo, G * u_hi), axis=1)
        bot = f0 + jnp.sum(jnp.minimum(G * u_lo, G * u_hi), axis=1)
        if dyn.Gd is not None:
            Gd = jnp.asarray(dyn.Gd(x, t, *args), x.dtype)
            d_lo, d_hi = jnp.asarray(dyn.d_lo, x.dtype), jnp.asarray(dyn.d_hi, x.dtype)
            top = top + jnp.sum(jnp.maximum(Gd * d_lo, Gd * d_hi), axis=1)
            bot = bot + jnp.sum(jnp.minimum(Gd * d_lo, Gd * d_hi), axis=1)
        v = self.scale * jnp.asarray(b, x.dtype) + self.period * jnp.maximum(jnp.abs(top), jnp.abs(bot))
        return jnp.where(inside, v, 0.0)

    def _make_table(self) -> tuple:
        """(edges, base parts, drift parts): the global sups of the two parts on pieces of
        [0, T], read by ``__call__`` inside compiled code (their sum bounds the global sup)."""
        T = self.horizon
        edges = np.array([0.0, T]) if self.time_invariant else np.linspace(0.0, T, _TIME_PIECES + 1)
        clo, chi = _cells(*self.domain, _TABLE_CELLS)
        bases, drifts = [], []
        for t0, t1 in zip(edges[:-1], edges[1:]):
            b, dr = self._parts(clo, chi, float(t0), float(t1), law=False)  # read at any (traced) scale
            bases.append(tuple(map(float, b.max(0))))
            drifts.append(tuple(map(float, dr.max(0))))
        return tuple(map(float, edges)), tuple(bases), tuple(drifts)

    def __call__(self, t):
        """The global box (n,): a sound sup of the effective error over the grid's box at
        forward time t (s). Inside compiled code (t traced) the sum of the two parts' sups
        over the piece of [0, T] holding t."""
        if isinstance(t, jax.core.Tracer) or isinstance(self.scale, jax.core.Tracer):
            edges, bases, drifts = (jnp.asarray(v, jnp.float32) for v in self.table)
            k = jnp.clip(jnp.searchsorted(edges, t, side="right") - 1, 0, bases.shape[0] - 1)
            return self.scale * bases[k] + drifts[k]
        return self.global_sup(t, t)

    def global_sup(self, t0, t1) -> np.ndarray:
        """A sound sup (n,) of the effective error over the grid's box and [t0, t1] (s)."""
        clo, chi = _cells(*self.domain, _GLOBAL_CELLS)
        return self.sup_box(clo, chi, t0, t1).max(0)

    def global_inf(self, t0, t1) -> np.ndarray:
        """A sound inf (n,), >= 0, over the grid's box and [t0, t1]: scale times the base's."""
        lo = self.domain[0][None]
        _, _, t0, t1 = self._check(lo, lo, t0, t1)
        s = float(np.asarray(self.scale))
        if getattr(self.base, "state_dependent", False):
            return np.clip(s * np.asarray(self.base.global_inf(t0, t1), float), 0.0, None)
        return s * error_inf(self.base, t0, t1, self.n)

    def scaled(self, s) -> "SampledDataError":
        """The base bound scaled by s (the drift term is the dynamics', it does not scale)."""
        return SampledDataError(self.base, self.dynamics, self.period, self.grid, self.horizon, self.scale * s,
                                self.controller, self.f_global, self.table, self.time_invariant)

    def describe(self) -> dict:
        """The model, the period, the base bound and the global speed bound, as JSON."""
        sc = self.scale
        Fg = np.asarray(self.f_global, float)
        return {"type": "SampledDataError", "model": MODEL.format(period=self.period), "period_s": self.period,
                "base": describe_error(self.base),
                "scale": "traced" if isinstance(sc, jax.core.Tracer) else float(np.asarray(sc)),
                "speed_bound_global": Fg.tolist(), "drift_global": (self.period * Fg).tolist(),
                "controls": ("the control limits [u_lo, u_hi] (every held control lies in them)" if self.controller is None
                             else "the interval inclusion of clip(pi) over the estimates a sample can give, within "
                                  "the control limits"),
                "rule": ("|e_k + x(t_k) - x(t)| <= sup of the base over the states within period * F of x(t) (in the "
                         "grid's box) and [t - period, t], plus period * F, F a sound sup of |f| over the states one "
                         "hold visits (the grid's box plus one spacing), the control limits and the disturbance box "
                         "(docs/concepts/sampled_data.md)")}


def label(description: dict, error: SampledDataError, rule: str) -> dict:
    """A verification's description relabelled for the sampled-data model: the answer names
    the model and the period (conservative, never exact; ``rule`` the leaving-the-grid rule's
    words), and ``sampled_data`` records the period and the inflation."""
    model = MODEL.format(period=error.period)
    out = dict(description)
    out["answer"] = f"conservative ({model}; sound over-approximation of the sampled loop's BRT; {rule})"
    out["method"] = f"{description.get('method', '')}; {model}"
    out["sampled_data"] = {"model": model, "controller_period_s": error.period,
                           "speed_bound_global": list(error.f_global),
                           "drift_global": (error.period * np.asarray(error.f_global)).tolist(),
                           "base_error": describe_error(error.base)}
    return out
