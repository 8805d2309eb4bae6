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
e_k is checked on the replay's own float64 trajectory: |e_k| <= ebar(x(s), s) at the piece's
start and at every substep end. In the sampled-data loop (``controller_period`` Δ s) the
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
    instant of the piece and every d_k in its box; ``confirmed`` (B,) = admissible and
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


def _replay_program_general(dynamics, controller, failure, error, sched: PieceSchedule, substeps: int, zoh: bool):
    """The replay of ``_replay_program`` for a state-dependent bound ``error`` (or None: a
    bound of t only, checked outside) and/or the zero-order hold (``zoh``: u sampled at the
    piece start and held), ``substeps`` per piece: (min l, min l over every second substep
    end, admissible (bool): |e_k| <= error.at(y, s) at the piece starts and, continuous, at
    every substep end). Float64, written apart from the falsifiers' loop."""
    starts, lengths = sched.starts, sched.lengths
    kd = disturbance_count(dynamics)
    sd = error is not None

    def build():
        u_lo = lambda: jnp.asarray(dynamics.u_lo, jnp.float64)
        u_hi = lambda: jnp.asarray(dynamics.u_hi, jnp.float64)
        ctrl = lambda xh: jnp.clip(controller.one(xh), u_lo(), u_hi())

        def within(e, y, s):
            return jnp.all(jnp.abs(e) <= error.at(y, s)) if sd else jnp.asarray(True)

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
                    y, mm, mm2, okk = c
                    s = t0 + j * hs
                    k1 = rhs(y, s)
                    k2 = rhs(y + 0.5 * hs * k1, s + 0.5 * hs)
                    k3 = rhs(y + 0.5 * hs * k2, s + 0.5 * hs)
                    k4 = rhs(y + hs * k3, s + hs)
                    y = y + hs / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
                    ly = failure(y)
                    if not zoh:  # the error is held while the state moves: admissible all along
                        okk = okk & within(e, y, s + hs)
                    return (y, jnp.fmin(mm, ly), jnp.where(j % 2 == 1, jnp.fmin(mm2, ly), mm2), okk), None

                (x, m, m2, ok), _ = jax.lax.scan(sub, (x, m, m2, ok), jnp.arange(substeps))
                return (x, m, m2, ok), None

            l0 = failure(x0)
            (_, m, m2, ok), _ = jax.lax.scan(piece, (x0, l0, l0, jnp.asarray(True)),
                                             (es, ds, jnp.asarray(starts), jnp.asarray(lengths)))
            return m, m2, ok

        return jax.jit(jax.vmap(one))

    objects = (dynamics, controller, failure) + ((error,) if sd else ())
    settings = (float(sched.horizon), float(sched.dt), int(substeps), bool(zoh), sd)
    return program("replay_general", objects, settings, build)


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

    A state-dependent bound (``rovercore.state_error``): |e_k| <= ebar(x(s), s) at the fine
    replay's own states, at the piece start and every substep end (the two resolutions
    differ there by the error estimate; the finer one decides).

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
            fine = _replay_program_general(dynamics, controller, failure, bound_obj, sched, substeps, zoh)
            coarse = _replay_program_general(dynamics, controller, failure, bound_obj, sched, substeps // 2, zoh)
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = pad_indices(ids, min(batch, 1 << max(3, (len(ids) - 1).bit_length())))
                args = (jnp.asarray(states[full]), jnp.asarray(errors[full]), jnp.asarray(disturbances[full]))
                mf, mf2, ok = (np.asarray(a)[:len(ids)] for a in fine(*args))
                mc = np.asarray(coarse(*args)[0], np.float64)[:len(ids)]
                fine_m[ids], est[ids] = mf, np.abs(np.asarray(mf2, np.float64) - mc)
                admissible[ids] &= ok.astype(bool)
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
