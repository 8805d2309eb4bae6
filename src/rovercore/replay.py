"""The independent replay that confirms a witness: a state proven unsafe by a concrete signal.

A falsifier or a worst-case rollout proposes a witness: a start x0 (n,) and an error signal
e_k (K, n) (with d_k (K, k) where the dynamics has Gd), held over the pieces of the horizon
(``dynamics.piece_schedule``), under which its own float32 loop reaches l <= 0. ``replay``
checks it apart from that loop: the same closed loop (docs/concepts/closed_loop.md:
u = clip(pi(x + e_k)) re-evaluated at every stage, f0, G and Gd at the stages' forward
times) integrated in float64 with classical RK4 at two resolutions, l at every substep end,
and every e_k admissible on a dense sampling of its piece. A witness is confirmed only when
the replay's min l + (the two resolutions' difference) <= -margin.

With a state-dependent bound ebar(x, t) (``rovercore.state_error``) the admissibility of
e_k is checked along the whole path, not at instants: for every substep [s, s + hs] from the
replay's float64 state y, an a-priori box (Picard: y +- r with hs * (a sound sup of |f| over
the box and [s, s + hs], f the closed-loop right-hand side by interval inclusion) <= r) holds
the exact path, which then lies in y + [0, hs] * (f's range over that box); e_k is admissible
iff |e_k| <= a sound inf of ebar over that box and the piece's time interval (``inf_box``;
for a ``GridError`` also its exact inf at the box's lattice points), and a substep with no
such box (law and dynamics with no interval rule, or an infinite control box) is not. In
the sampled-data loop (``controller_period`` Δ s) the
replay integrates the same zero-order hold: u = clip(pi(x(t_k) + e_k)) sampled at
t_k = k Δ and held over the piece (substeps of the held u); the error belongs to the sample,
|e_k| <= ebar(x(t_k), t_k) (ebar(t_k) for a bound of t only).

``confirm_candidates`` and ``confirm_candidates_into`` replay the candidates (min l <= 0) of
a batch of states, the step every falsifier and ``rollout.confirm`` share.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from ._util import pad_indices
from .dynamics import PieceSchedule, check_controller_period, disturbance_count, loop_pieces, piece_schedule, \
    zero_disturbance
from .interval import UnsupportedPrimitive, interval_bounds
from .perception import as_error, error_bound
from .programs import program

__all__ = ["Replay", "replay", "REPLAY_MARGIN", "confirm_candidates", "confirm_candidates_into",
           "check_replay_margin"]

REPLAY_MARGIN = 1e-6
"""The default replay margin, in l's units: a witness is confirmed iff the replay's
min l <= -(margin + its error estimate)."""


@dataclass(frozen=True)
class Replay:
    """The independent confirmation of B witnesses.

    ``min_l`` (B,): min of l over t_0 and every substep end of the fine replay (float64);
    ``error_estimate`` (B,): |difference| of the two resolutions' minima at their common
    instants; ``admissible`` (B,): every piece's error lies in ebar(t) at every sampled
    instant of the piece (a state-dependent bound: over an enclosure of every substep's
    path, ``replay``) and every d_k in its box; ``confirmed`` (B,) = admissible and
    min_l + error_estimate <= -margin; ``margin`` (l's units) and ``substeps`` (per piece).
    """

    min_l: np.ndarray
    error_estimate: np.ndarray
    admissible: np.ndarray
    confirmed: np.ndarray
    margin: float
    substeps: int


_DENSE = {}  # (id of the bound, horizon, dt, samples, n) -> (bound, (K, n)): replays of one run share it


def _dense_bound(error, sched: PieceSchedule, n: int, samples: int) -> np.ndarray:
    """min over ``samples`` instants of each piece (its ends included) of ebar(t): (K, n),
    each instant through ``perception.error_bound``."""
    err = as_error(error)
    if err.time_invariant:
        return np.broadcast_to(error_bound(err, 0.0, n), (sched.K, n))
    key = (id(error), sched.horizon, sched.dt, samples, n)
    hit = _DENSE.get(key)
    if hit is not None and hit[0] is error:
        return hit[1]
    frac = np.linspace(0.0, 1.0, samples)
    out = np.empty((sched.K, n))
    for k, (a, h, c) in enumerate(zip(sched.starts, sched.lengths, sched.ends)):
        ts = [float(a)] + [float(a + f * h) for f in frac[1:-1]] + [float(c)]
        out[k] = np.min([error_bound(err, t, n) for t in ts], axis=0)
    if len(_DENSE) > 32:
        _DENSE.clear()
    _DENSE[key] = (error, out)
    return out


def _replay_program(dynamics, controller, failure, T, dt, substeps):
    """float64 RK4, ``substeps`` per piece, of the loop under held (e_k, d_k): min l over
    t_0 and every substep end, and over every second one. Written apart from loop_step (the
    dynamics' __call__ and the controller directly), compiled under 64-bit floats."""
    sched = piece_schedule(T, dt)
    starts, lengths = sched.starts, sched.lengths
    kd = disturbance_count(dynamics)

    def build():
        def rhs(y, s, e, d):
            u = jnp.clip(controller.one(y + e), jnp.asarray(dynamics.u_lo, jnp.float64),
                         jnp.asarray(dynamics.u_hi, jnp.float64))
            return dynamics(y, u, s, d if kd else None)

        def one(x0, es, ds):
            def piece(carry, inp):
                x, m, m2 = carry
                e, d, t0, h = inp
                hs = h / substeps

                def sub(c, j):
                    y, mm, mm2 = c
                    s = t0 + j * hs
                    k1 = rhs(y, s, e, d)
                    k2 = rhs(y + 0.5 * hs * k1, s + 0.5 * hs, e, d)
                    k3 = rhs(y + 0.5 * hs * k2, s + 0.5 * hs, e, d)
                    k4 = rhs(y + hs * k3, s + hs, e, d)
                    y = y + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                    ly = failure(y)
                    return (y, jnp.fmin(mm, ly), jnp.where(j % 2 == 1, jnp.fmin(mm2, ly), mm2)), None

                (x, m, m2), _ = jax.lax.scan(sub, (x, m, m2), jnp.arange(substeps))
                return (x, m, m2), None

            l0 = failure(x0)
            (_, m, m2), _ = jax.lax.scan(piece, (x0, l0, l0), (es, ds, jnp.asarray(starts), jnp.asarray(lengths)))
            return m, m2

        return jax.jit(jax.vmap(one))

    return program("replay", (dynamics, controller, failure), (float(T), float(dt), int(substeps)), build)


_PICARD_TRIES = 6  # a-priori enclosures tried per substep: r grows to 2 hs F between tries


def _closed_loop_sup(dynamics, controller, kd):
    """sup_abs(lo, hi, s0, s1, e, d) -> (n,): a sound sup of |dynamics(z, clip(pi(z + e)), s, d)|
    over the box z in [lo, hi] (n,) and s in [s0, s1], e (n,) and d (k,) held (float64, JAX,
    traceable). The closed-loop right-hand side by interval inclusion
    (``rovercore.interval``); where the law has no interval rule, u ranges over the control
    box [u_lo, u_hi] (an infinite box gives an infinite sup: no enclosure). Built at trace time."""
    u_lo = np.asarray(dynamics.u_lo, np.float64).reshape(-1)
    u_hi = np.asarray(dynamics.u_hi, np.float64).reshape(-1)
    m = len(u_lo)

    def sup_abs(lo, hi, s0, s1, e, d):
        nx = lo.shape[0]

        def closed(w):
            z, s, ee, dd = w[:nx], w[nx], w[nx + 1:2 * nx + 1], w[2 * nx + 1:]
            u = jnp.clip(controller.one(z + ee), jnp.asarray(u_lo), jnp.asarray(u_hi))
            return dynamics(z, u, s, dd if kd else None)

        def opened(w):
            z, s, u, dd = w[:nx], w[nx], w[nx + 1:nx + 1 + m], w[nx + 1 + m:]
            return dynamics(z, u, s, dd if kd else None)

        s0, s1 = jnp.reshape(s0, (1,)), jnp.reshape(s1, (1,))
        try:
            a = jnp.concatenate([lo, s0, e, d])
            b = jnp.concatenate([hi, s1, e, d])
            flo, fhi = interval_bounds(closed, a, b)
        except UnsupportedPrimitive:
            if not (np.all(np.isfinite(u_lo)) and np.all(np.isfinite(u_hi))):
                return jnp.full(lo.shape, -jnp.inf, lo.dtype), jnp.full(lo.shape, jnp.inf, lo.dtype)
            a = jnp.concatenate([lo, s0, jnp.asarray(u_lo, lo.dtype), d])
            b = jnp.concatenate([hi, s1, jnp.asarray(u_hi, lo.dtype), d])
            try:
                flo, fhi = interval_bounds(opened, a, b)
            except UnsupportedPrimitive:
                return jnp.full(lo.shape, -jnp.inf, lo.dtype), jnp.full(lo.shape, jnp.inf, lo.dtype)
        flo = jnp.where(jnp.isnan(flo), -jnp.inf, flo).astype(lo.dtype)
        fhi = jnp.where(jnp.isnan(fhi), jnp.inf, fhi).astype(lo.dtype)
        return flo, fhi

    return sup_abs


def _replay_program_general(dynamics, controller, failure, error, sched: PieceSchedule, substeps: int, zoh: bool,
                            enclose: bool = False):
    """The replay of ``_replay_program`` for a state-dependent bound ``error`` (or None: a
    bound of t only, checked outside) and/or the zero-order hold (``zoh``: u sampled at the
    piece start and held), ``substeps`` per piece: (min l, min l over every second substep
    end, admissible (bool): |e_k| <= error.at(y, s) at the piece starts). ``enclose`` (the
    continuous loop under a state-dependent bound) adds, per substep [s, s + hs] from y,
    the a-priori enclosure of the exact path: (y (K * substeps, n), r (K * substeps, n),
    found (K * substeps,) bool) with the path in the box y +- r all through the substep
    where found (Picard: hs * sup |f| over the box and [s, s + hs] <= r). Float64, written
    apart from the falsifiers' loop."""
    starts, lengths = sched.starts, sched.lengths
    kd = disturbance_count(dynamics)
    sd = error is not None

    def build():
        u_lo = lambda: jnp.asarray(dynamics.u_lo, jnp.float64)
        u_hi = lambda: jnp.asarray(dynamics.u_hi, jnp.float64)
        ctrl = lambda xh: jnp.clip(controller.one(xh), u_lo(), u_hi())
        sup_abs = _closed_loop_sup(dynamics, controller, kd) if enclose else None

        def within(e, y, s):
            return jnp.all(jnp.abs(e) <= error.at(y, s)) if sd else jnp.asarray(True)

        def picard(y, f, s, hs, e, d):
            # r >= hs * sup |f| over (y +- r) x [s, s + hs] holds the exact path from y in the box
            # (Picard); inside it x(s + tau) - y is the integral of f over [0, tau], so the path lies
            # in y + [0, hs] * [f_lo, f_hi] (f's range over the box): the tighter box returned
            tiny = 1e-12 * (1.0 + jnp.abs(y))
            r = 2.0 * hs * jnp.abs(f) + tiny
            found = jnp.asarray(False)
            blo, bhi = jnp.full_like(y, -jnp.inf), jnp.full_like(y, jnp.inf)
            for _ in range(_PICARD_TRIES):
                flo, fhi = sup_abs(y - r, y + r, s, s + hs, e, d)
                F = jnp.maximum(jnp.abs(flo), jnp.abs(fhi))
                ok = jnp.all(hs * F <= r) & jnp.all(jnp.isfinite(F)) & ~found
                blo = jnp.where(ok, y + hs * jnp.minimum(flo, 0.0) - tiny, blo)
                bhi = jnp.where(ok, y + hs * jnp.maximum(fhi, 0.0) + tiny, bhi)
                r = jnp.where(found | ok, r, 2.0 * hs * F + tiny)
                found = found | ok
            return blo, bhi, found

        def one(x0, es, ds):
            def piece(carry, inp):
                x, m, m2, ok = carry
                e, d, t0, h = inp
                hs = h / substeps
                ok = ok & within(e, x, t0)
                u_held = ctrl(x + e)
                rhs = (lambda y, s: dynamics(y, u_held, s, d if kd else None)) if zoh else \
                    (lambda y, s: dynamics(y, ctrl(y + e), s, d if kd else None))

                def sub(c, j):
                    y, mm, mm2 = c
                    s = t0 + j * hs
                    k1 = rhs(y, s)
                    k2 = rhs(y + 0.5 * hs * k1, s + 0.5 * hs)
                    k3 = rhs(y + 0.5 * hs * k2, s + 0.5 * hs)
                    k4 = rhs(y + hs * k3, s + hs)
                    out = picard(y, k1, s, hs, e, d) if enclose else ()
                    y_start = y
                    y = y + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                    ly = failure(y)
                    rec = (y_start,) + tuple(out) if enclose else ()
                    return (y, jnp.fmin(mm, ly), jnp.where(j % 2 == 1, jnp.fmin(mm2, ly), mm2)), rec

                (x, m, m2), rec = jax.lax.scan(sub, (x, m, m2), jnp.arange(substeps))
                return (x, m, m2, ok), rec

            l0 = failure(x0)
            (_, m, m2, ok), rec = jax.lax.scan(piece, (x0, l0, l0, jnp.asarray(True)),
                                               (es, ds, jnp.asarray(starts), jnp.asarray(lengths)))
            if enclose:
                ys, blo, bhi, found = rec
                return m, m2, ok, blo.reshape(-1, ys.shape[-1]), bhi.reshape(-1, ys.shape[-1]), found.reshape(-1)
            return m, m2, ok

        return jax.jit(jax.vmap(one))

    objects = (dynamics, controller, failure) + ((error,) if sd else ())
    settings = (float(sched.horizon), float(sched.dt), int(substeps), bool(zoh), sd, bool(enclose))
    return program("replay_general", objects, settings, build)


def _box_inf(err, lo, hi, t0, t1) -> np.ndarray:
    """A sound lower bound (N, n) of ebar over the boxes [lo, hi] (N, n) and [t0, t1] (s): the
    bound's ``inf_box`` on the boxes inside its domain, 0 on the others (ebar says nothing
    there: ``at`` is 0 outside the domain) and on non-finite boxes."""
    out = np.zeros(lo.shape)
    dlo, dhi = (np.broadcast_to(np.asarray(v, np.float64), lo.shape[-1:]) for v in err.domain)
    grid = getattr(err, "grid", None)
    per = np.array([bool(grid.is_periodic(i)) for i in range(lo.shape[-1])]) if grid is not None else \
        np.zeros(lo.shape[-1], bool)
    ok = np.all(np.isfinite(lo) & np.isfinite(hi), axis=1) & np.all(per | ((lo >= dlo) & (hi <= dhi)), axis=1)
    if np.any(ok):
        sel = np.flatnonzero(ok)
        # padded to a power of two (repeating a box) so a bound compiled per batch shape compiles few
        full = pad_indices(sel, 1 << max(3, (len(sel) - 1).bit_length()))
        out[sel] = err.inf_box(lo[full], hi[full], t0, t1)[:len(sel)]
        if grid is not None and hasattr(err, "values"):
            out[sel] = np.maximum(out[sel], _grid_inf(err, lo[sel], hi[sel], t0, t1))
    return out


@jax.jit
def _at_many(err, pts, ts):
    """err.at at every state of pts (M, n) and time of ts (T,): (M, T, n)."""
    return jax.vmap(lambda x: jax.vmap(lambda t: err.at(x, t))(ts))(pts)


def _grid_inf(err, lo, hi, t0, t1) -> np.ndarray:
    """A GridError's inf over the boxes [lo, hi] (N, n) and [t0, t1], tighter than its
    ``inf_box`` (which takes every node of the cells a box touches): multilinear in x within a
    cell and linear in t between time slices, ebar's inf over a box is attained where each
    coordinate is a box end or a grid line inside the box, and t is t0, t1 or a time node
    inside. Evaluated there (``at``, less its float32 rounding) for the boxes that cross at most
    one grid line per axis; 0 (no information) for the others."""
    g = err.grid
    N, n = lo.shape
    a0, dx = np.asarray(g.lo, np.float64), np.asarray(g.spacing, np.float64)
    j0 = np.floor((lo - a0) / dx) + 1.0  # the first grid line above lo
    line = a0 + j0 * dx
    count = np.floor((hi - a0) / dx) - j0 + 1.0  # grid lines in (lo, hi]
    simple = np.all(count <= 1, axis=1)
    out = np.zeros((N, n))
    if not np.any(simple):
        return out
    l, h = lo[simple], hi[simple]
    mid = np.where(count[simple] >= 1, line[simple], l)
    cands = np.stack([l, h, mid], axis=2)  # (S, n, 3)
    combo = np.stack(np.meshgrid(*[np.arange(3)] * n, indexing="ij"), -1).reshape(-1, n)  # (3^n, n)
    pts = cands[:, np.arange(n)[None, :], combo]  # (S, 3^n, n)
    ts = [t0, t1]
    if err.times is not None:
        ts += [float(t) for t in np.asarray(err.times, np.float64) if t0 < t < t1]
    S, C = pts.shape[:2]
    flat = pts.reshape(-1, n)
    M = len(flat)
    full = np.concatenate([flat, np.repeat(flat[:1], (1 << max(3, (M - 1).bit_length())) - M, 0)])
    vals = np.asarray(_at_many(err, jnp.asarray(full), jnp.asarray(ts)), np.float64)[:M]
    vals = vals.reshape(S, C, len(ts), n).min(axis=(1, 2))
    top = float(np.max(np.abs(np.asarray(err.values, np.float64))))
    out[simple] = np.maximum(vals - 64 * np.finfo(np.float32).eps * (1.0 + top), 0.0)
    return out


def _enclosed_admissible(err, errors, lo, hi, found, sched: PieceSchedule, substeps: int) -> np.ndarray:
    """(b,) bool: every substep's path box [lo, hi] (found) has |e_k| <= inf of ebar over the
    box and the substep's piece [t_k, t_k + h_k]. ``errors`` (b, K, n); ``lo``, ``hi``
    (b, K * substeps, n); ``found`` (b, K * substeps)."""
    b, K, n = errors.shape
    good = found.astype(bool) & np.all(np.isfinite(lo) & np.isfinite(hi), axis=2)
    lo = np.where(good[..., None], lo, np.nan)
    hi = np.where(good[..., None], hi, np.nan)
    inf = np.zeros((b, K * substeps, n))
    if err.time_invariant:
        t0, t1 = float(sched.starts[0]), float(sched.ends[-1])
        inf = _box_inf(err, lo.reshape(-1, n), hi.reshape(-1, n), t0, t1).reshape(b, K * substeps, n)
    else:
        lo4, hi4 = lo.reshape(b, K, substeps, n), hi.reshape(b, K, substeps, n)
        inf = inf.reshape(b, K, substeps, n)
        for k, (a, c) in enumerate(zip(sched.starts, sched.ends)):
            inf[:, k] = _box_inf(err, lo4[:, k].reshape(-1, n), hi4[:, k].reshape(-1, n), float(a),
                                 float(c)).reshape(b, substeps, n)
        inf = inf.reshape(b, K * substeps, n)
    e_sub = np.repeat(np.abs(errors), substeps, axis=1)  # (b, K * substeps, n): e_k over its substeps
    return np.all(good, axis=1) & np.all(e_sub <= inf, axis=(1, 2))


def replay(dynamics, controller, error, failure, states, errors, *, dt: float, horizon: float, disturbances=None,
           margin: float = REPLAY_MARGIN, substeps: int = 16, admissibility_samples: int = 17,
           batch: int = 1024, controller_period: float | None = None) -> Replay:
    """Confirm witnesses independently of the falsifiers' loop.

    ``states`` (B, n), ``errors`` (B, K, n) and ``disturbances`` (B, K, k) (where the
    dynamics has Gd; None: d = 0 clipped into its box) are re-integrated with float64 RK4,
    ``substeps`` (>= 2, even) steps per piece of the K pieces of ``horizon`` (s) at ``dt``
    (s), and with half as many, e_k and d_k held, u = clip(pi(x + e_k)) at every stage. The
    difference of the two resolutions' minima of l (at their common instants) is the error
    estimate added to ``margin`` (l's units). Each piece's error is checked against
    ebar(t) at ``admissibility_samples`` instants of the piece (its ends included).
    ``batch``: states per compiled call.

    A state-dependent bound (``rovercore.state_error``), continuous loop: |e_k| <=
    ebar(x(t_k), t_k) at each piece start, and for each fine substep [s, s + hs] from its
    float64 state y, |e_k| <= a sound inf of ebar over a box enclosing the exact path from y
    over the substep and over the piece's time interval: the box y + [0, hs] * [f_lo, f_hi],
    [f_lo, f_hi] the interval range of the closed-loop right-hand side over an a-priori box
    y +- r that passes the Picard check hs * sup |f| <= r (r from 2 hs |f(y)|, grown to
    2 hs sup |f| up to 6 times; the control box [u_lo, u_hi] where the law has no interval
    rule). A substep with no such box is not admissible.

    ``controller_period`` Δ (s; None: the continuous loop): the sampled-data loop, pieces
    of length Δ (the last ends at the horizon), u = clip(pi(x(t_k) + e_k)) sampled at each
    piece start and held, ``substeps`` * ceil(Δ / dt) RK4 substeps per piece (``dt`` is the
    falsifier's integration step); |e_k| <= ebar(x(t_k), t_k) at the sample only.
    """
    states = np.asarray(states, np.float64)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    B, n = states.shape
    period = check_controller_period(controller_period)
    sched, per_piece = loop_pieces(horizon, dt, period)
    K = sched.K
    errors = np.asarray(errors, np.float64)
    if errors.shape != (B, K, n):
        at_ = f"dt = {dt} s" if period is None else f"a controller period of {period} s"
        raise ValueError(f"errors must be (B, K, n) = {(B, K, n)} for {horizon} s at {at_}, got {errors.shape}")
    kd = disturbance_count(dynamics)
    if kd:
        lo, hi = np.asarray(dynamics.d_lo, np.float64), np.asarray(dynamics.d_hi, np.float64)
        if disturbances is None or np.size(disturbances) == 0:
            disturbances = np.broadcast_to(np.asarray(zero_disturbance(dynamics), np.float64), (B, K, kd))
        disturbances = np.asarray(disturbances, np.float64)
        if disturbances.shape != (B, K, kd):
            raise ValueError(f"disturbances must be (B, K, k) = {(B, K, kd)}, got {disturbances.shape}")
        d_ok = np.all((disturbances >= lo) & (disturbances <= hi), axis=(1, 2))
    else:
        disturbances = np.zeros((B, K, 0))
        d_ok = np.ones(B, bool)
    if substeps < 2 or substeps % 2:
        raise ValueError(f"substeps must be even and >= 2, got {substeps}")
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"margin must be finite and >= 0, got {margin}")
    err = as_error(error)
    state_dep = bool(getattr(err, "state_dependent", False))
    if state_dep or period is not None:
        return _replay_general(dynamics, controller, err, failure, states, errors, disturbances, d_ok, sched,
                               substeps * (per_piece or 1), period is not None, state_dep, margin, batch)
    bound = _dense_bound(error, sched, n, max(2, int(admissibility_samples)))
    admissible = np.all(np.isfinite(errors), axis=(1, 2)) & np.all(np.abs(errors) <= bound[None], axis=(1, 2)) & d_ok
    fine_m = np.full(B, np.nan)
    est = np.full(B, np.nan)
    if B:
        with jax.enable_x64(True):
            fine = _replay_program(dynamics, controller, failure, horizon, dt, substeps)
            coarse = _replay_program(dynamics, controller, failure, horizon, dt, substeps // 2)
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = pad_indices(ids, min(batch, 1 << max(3, (len(ids) - 1).bit_length())))
                args = (jnp.asarray(states[full]), jnp.asarray(errors[full]), jnp.asarray(disturbances[full]))
                mf, mf2 = (np.asarray(a, np.float64)[:len(ids)] for a in fine(*args))
                mc, _ = (np.asarray(a, np.float64)[:len(ids)] for a in coarse(*args))
                fine_m[ids], est[ids] = mf, np.abs(mf2 - mc)
    confirmed = admissible & np.isfinite(fine_m) & np.isfinite(est) & (fine_m + est <= -margin)
    return Replay(fine_m, est, admissible, confirmed, float(margin), int(substeps))


def _replay_general(dynamics, controller, err, failure, states, errors, disturbances, d_ok, sched, substeps, zoh,
                    state_dep, margin, batch) -> Replay:
    """``replay`` for a state-dependent bound and/or the zero-order hold (``zoh``)."""
    B, n = states.shape
    admissible = np.all(np.isfinite(errors), axis=(1, 2)) & d_ok
    if not state_dep:
        # a bound of t only, in the sampled loop: the sample's error, at its instant t_k
        if err.time_invariant:
            bound = np.broadcast_to(error_bound(err, 0.0, n), (sched.K, n))
        else:
            bound = np.stack([error_bound(err, t, n) for t in sched.starts])
        admissible &= np.all(np.abs(errors) <= bound[None], axis=(1, 2))
    fine_m, est = np.full(B, np.nan), np.full(B, np.nan)
    if B:
        with jax.enable_x64(True):
            bound_obj = err if state_dep else None
            enclose = state_dep and not zoh  # the error is held while the state moves: the whole path
            fine = _replay_program_general(dynamics, controller, failure, bound_obj, sched, substeps, zoh, enclose)
            coarse = _replay_program_general(dynamics, controller, failure, bound_obj, sched, substeps // 2, zoh)
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = pad_indices(ids, min(batch, 1 << max(3, (len(ids) - 1).bit_length())))
                args = (jnp.asarray(states[full]), jnp.asarray(errors[full]), jnp.asarray(disturbances[full]))
                outs = [np.asarray(a)[:len(ids)] for a in fine(*args)]
                mf, mf2, ok = outs[:3]
                mc = np.asarray(coarse(*args)[0], np.float64)[:len(ids)]
                fine_m[ids], est[ids] = mf, np.abs(np.asarray(mf2, np.float64) - mc)
                admissible[ids] &= ok.astype(bool)
                if enclose:
                    blo, bhi, found = outs[3:]
                    admissible[ids] &= _enclosed_admissible(err, errors[ids], np.asarray(blo, np.float64),
                                                            np.asarray(bhi, np.float64), found, sched, substeps)
    confirmed = admissible & np.isfinite(fine_m) & np.isfinite(est) & (fine_m + est <= -margin)
    return Replay(fine_m, est, admissible, confirmed, float(margin), int(substeps))


def check_replay_margin(margin) -> float:
    """``margin`` (l's units) as a float, or a ValueError unless it is finite and >= 0."""
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"replay_margin must be finite and >= 0, got {margin}")
    return float(margin)


def confirm_candidates(dynamics, controller, error, failure, states, min_l, signals: Callable, *, dt: float,
                       horizon: float, margin: float, idx=None,
                       controller_period: float | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Replay the candidates (min_l <= 0) among the indices ``idx`` (default all) of ``states``
    (B, n): (confirmed (B,) bool, replay_min_l (B,), NaN where nothing was replayed).
    ``signals(ids)`` gives the candidates' (errors (b, K, n), disturbances (b, K, k) or None);
    ``dt``, ``horizon`` (s), ``margin`` (l's units) and ``controller_period`` (s) go to ``replay``."""
    B = len(min_l)
    confirmed, replay_min_l = np.zeros(B, bool), np.full(B, np.nan)
    confirm_candidates_into(confirmed, replay_min_l, dynamics, controller, error, failure, states, min_l, signals,
                            dt=dt, horizon=horizon, margin=margin, idx=idx, controller_period=controller_period)
    return confirmed, replay_min_l


def confirm_candidates_into(confirmed: np.ndarray, replay_min_l: np.ndarray, dynamics, controller, error, failure,
                            states, min_l, signals: Callable, *, dt: float, horizon: float, margin: float, idx=None,
                            chunk: int = 4096, controller_period: float | None = None) -> None:
    """``confirm_candidates`` writing into ``confirmed`` (B,) and ``replay_min_l`` (B,) in place:
    only the candidates' entries change (a falsifier keeps one pair of arrays over its
    snapshots or starts). ``chunk``: candidates per ``replay`` call."""
    idx = np.arange(len(min_l)) if idx is None else np.asarray(idx)
    cand = idx[np.asarray(min_l)[idx] <= 0]
    for c in range(0, len(cand), chunk):
        ids = cand[c:c + chunk]
        e, d = signals(ids)
        r = replay(dynamics, controller, error, failure, np.asarray(states)[ids], e, dt=dt, horizon=horizon,
                   disturbances=d, margin=margin, controller_period=controller_period)
        confirmed[ids], replay_min_l[ids] = r.confirmed, r.min_l
