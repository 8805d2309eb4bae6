"""Adversarial falsification: projected-gradient descent on a soft minimum of l along the
rollout over the whole error (and disturbance) signal, from several random starts."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._util import pad_indices, progress_bar
from ..controllers.base import check_at_state
from ..dynamics import admissible_bounds, check_controller_period, disturbance_count, piece_schedule, sample_bounds
from ..perception import as_error
from ..programs import program
from ..replay import REPLAY_MARGIN, check_replay_margin, confirm_candidates_into
from .result import Falsification, mode_label
from .simulate import clipped_control, loop_arrays, piece_step, simulate

__all__ = ["adversarial"]


def adversarial(dynamics, controller, error, failure, states, horizon: float, *, starts: int = 4,
                iterations: int = 100, dt: float = 0.01, seed: int = 0, temperature: float = 0.05,
                step_size: float = 0.2, batch: int = 256, index_offset: int = 0,
                stop_when_falsified: bool = True, init_errors=None, init_disturbances=None,
                replay_margin: float = REPLAY_MARGIN, progress: bool = True,
                controller_period: float | None = None) -> Falsification:
    """Projected gradient on a soft minimum of l along the rollout, multi-start, over the
    error signal and (where the dynamics has Gd) the disturbance signal; ``states`` (B, n),
    ``horizon`` and ``dt`` in s.

    ``init_errors`` (B, K, n) (and ``init_disturbances`` (B, K, k)): one more start,
    searched first, from these signals (clipped to their boxes), e.g. the value function's
    worst case from ``value_guided(keep_errors=True)``.

    The signals are parametrised per piece, e_k in [-ebar_k, ebar_k] (ebar_k the piece's
    admissible bound) and d_k in [d_lo, d_hi] (projection by clipping); the update is a
    normalised (sign) gradient step of ``step_size`` times the box half-width. The reported
    min l is the hard minimum of the final signal; candidates (min l <= 0) are replayed.
    Start s of state i is drawn from a key of (seed, s, index_offset + i), so batches of
    states agree with one run over all of them. ``stop_when_falsified``: a state whose
    witness is confirmed after a start gets no further starts, and a seed that already
    gives a confirmed witness is kept as it is, unsearched.

    A state-dependent bound (``rovercore.state_error``): the search variable is the
    direction w_k in [-1, 1]^n per piece and the error w_k times the bound along the
    trajectory (``dynamics.held_error``); the returned ``errors`` are the errors held, and
    ``init_errors`` enter as their signs (the corners of the bound, where a worst case
    usually lies). ``controller_period`` Δ (s): the zero-order-hold loop (pieces of Δ,
    ``dt`` the RK4 substep), e_k within the bound at the sampling instant.
    """
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    if B:  # a wrong output count or a missing state component: a clear error, not a shape error later
        check_at_state(controller, np.asarray(states[0]), dynamics)
    replay_margin = check_replay_margin(replay_margin)
    period = check_controller_period(controller_period)
    err = as_error(error)
    state_dep = bool(getattr(err, "state_dependent", False))
    if state_dep or period is not None:
        sched, ts, hs, sub = loop_arrays(horizon, dt, period)
    else:
        sched = piece_schedule(horizon, dt)
    K = sched.K
    if state_dep:
        # the search runs over directions w in [-1, 1]; the bound is read along the trajectory
        ebar = jnp.ones((K, n), jnp.float32)
    else:
        ebar = jnp.asarray(admissible_bounds(error, sched, n) if period is None else sample_bounds(error, sched, n))
    safe_ebar = jnp.where(ebar > 0, ebar, 1.0)
    kd = disturbance_count(dynamics)
    if kd:
        d_lo, d_hi = jnp.asarray(dynamics.d_lo, jnp.float32), jnp.asarray(dynamics.d_hi, jnp.float32)
    else:
        d_lo = d_hi = jnp.zeros((0,), jnp.float32)
    d_mid, d_half = 0.5 * (d_lo + d_hi), 0.5 * (d_hi - d_lo)
    if state_dep:
        step = piece_step(dynamics, clipped_control(dynamics, controller), failure, sub, err)

        def sim_held(x0, w, d):
            """(min l, l per piece (K,), the errors held (K, n)) under directions w (K, n)."""
            def body(carry, inp):
                x, m = carry
                wk, dk, t, h = inp
                x, lx, e = step(x, t, h, wk, dk if kd else None)
                return (x, jnp.fmin(m, lx)), (lx, e)

            (_, m), (ls, es) = jax.lax.scan(body, (x0, failure(x0)), (w, d, ts, hs))
            return m, ls, es

        sim = lambda x0, w, d: sim_held(x0, w, d)[:2]
        held = lambda x0, w, d: sim_held(x0, w, d)[2]
    else:
        sim = lambda x0, e, d: simulate(dynamics, controller, failure, x0, e, dt, d if kd else None, horizon=horizon,
                                        controller_period=period)
        held = lambda x0, e, d: e

    def soft(x0, e, d):
        _, ls = sim(x0, e, d)
        return -temperature * jax.nn.logsumexp(-ls / temperature)

    grad = jax.grad(soft, argnums=(1, 2))

    def optimise(x0, e0, d0):
        def it(c, _):
            e, d = c
            ge, gd = grad(x0, e, d)
            e = jnp.clip(e - step_size * ebar * jnp.sign(ge), -ebar, ebar)
            d = jnp.clip(d - step_size * d_half * jnp.sign(gd), d_lo, d_hi)
            return (e, d), None

        (e, d), _ = jax.lax.scan(it, (e0, d0), None, length=iterations)
        # also try the bang-bang signals of the final iterate (at the box faces), and keep
        # the start itself if the search made it worse (a seeded start is never lost)
        e_bang = jnp.sign(e / safe_ebar) * ebar
        d_bang = jnp.where(d >= d_mid, d_hi, d_lo)
        es, ds = jnp.stack([e, e_bang, e0]), jnp.stack([d, d_bang, d0])
        ms = jax.vmap(lambda a, b: sim(x0, a, b)[0])(es, ds)
        b = jnp.argmin(jnp.where(jnp.isnan(ms), jnp.inf, ms))  # ties: the first (the searched signal)
        return ms[b], held(x0, es[b], ds[b]), ds[b]

    # one compiled program per problem and settings: in_batches units and repeated calls reuse it
    settings = (K, float(dt), float(horizon), int(iterations), float(step_size), float(temperature),
                np.asarray(ebar).tobytes())
    problem = (dynamics, controller, failure)
    if state_dep or period is not None:
        settings = settings + (period, state_dep)
        problem = problem + ((err,) if state_dep else ())
    run = program("adversarial", problem, settings, lambda: jax.jit(jax.vmap(optimise)))
    key = jax.random.PRNGKey(seed)

    def start_signals(k, i):
        kk = jax.random.fold_in(k, i)
        e = jax.random.uniform(kk, (K, n), minval=-1.0, maxval=1.0) * ebar
        d = jnp.clip(d_mid + jax.random.uniform(jax.random.fold_in(kk, 1), (K, kd), minval=-1.0, maxval=1.0)
                     * d_half, d_lo, d_hi)
        return e, d

    starts_of = program("adversarial_starts", (dynamics,), settings, lambda: jax.jit(jax.vmap(
        start_signals, in_axes=(None, 0))))
    best_l = np.full(B, np.inf, np.float32)
    best_e = np.zeros((B, K, n), np.float32)
    best_d = np.broadcast_to(np.asarray(d_mid, np.float32), (B, K, kd)).copy()
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    conf = lambda ids: confirm_candidates_into(confirmed, rml, dynamics, controller, error, failure,
                                               np.asarray(states), best_l,
                                               lambda i: (best_e[i], best_d[i] if kd else None), dt=dt,
                                               horizon=horizon, margin=replay_margin, idx=ids,
                                               controller_period=period)
    if init_errors is not None:
        init_errors = np.asarray(init_errors, np.float32)
        if init_errors.shape != (B, K, n):
            raise ValueError(f"init_errors must be (B, K, n) = {(B, K, n)}, got {init_errors.shape}")
        if not np.all(np.isfinite(init_errors)):
            raise ValueError("init_errors contain non-finite values")
        # a state-dependent bound: the seeds' directions (their signs; the bound is the trajectory's)
        init_errors = np.sign(init_errors) if state_dep else np.clip(init_errors, -np.asarray(ebar), np.asarray(ebar))
        if init_disturbances is None or not kd:
            init_d = best_d.copy()
        else:
            init_d = np.asarray(init_disturbances, np.float32)
            if init_d.shape != (B, K, kd) or not np.all(np.isfinite(init_d)):
                raise ValueError(f"init_disturbances must be finite, (B, K, k) = {(B, K, kd)}, got {init_d.shape}")
            init_d = np.clip(init_d, np.asarray(d_lo), np.asarray(d_hi))
        if stop_when_falsified:
            # a seed that already gives a confirmed witness is one as it is: no search from it
            hard = program("adversarial_seeds", problem, settings[:3] + settings[7:], lambda: jax.jit(jax.vmap(
                lambda x0, e, d: (sim(x0, e, d)[0], held(x0, e, d)))))
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = pad_indices(ids, batch)
                m, e_held = hard(states[full], jnp.asarray(init_errors[full]), jnp.asarray(init_d[full]))
                m, e_held = np.asarray(m)[:len(ids)], np.asarray(e_held)[:len(ids)]
                hit = ids[m <= 0]
                best_l[hit], best_e[hit], best_d[hit] = m[m <= 0], e_held[m <= 0], init_d[hit]
            conf(np.flatnonzero(best_l <= 0))
            # an unconfirmed seed is searched like any start
            best_l[(best_l <= 0) & ~confirmed] = np.inf
    elif init_disturbances is not None:
        raise ValueError("init_disturbances need init_errors")
    first = -1 if init_errors is not None else 0
    bar = progress_bar((starts - first) * B, progress, "adversarial search (state-starts)")
    for s in range(first, starts):
        # a state confirmed falsified by an earlier start (or by its seed) is proven unsafe: no more starts for it
        active = np.flatnonzero(~confirmed) if stop_when_falsified else np.arange(B)
        bar.update(B - len(active))
        changed = []
        for c in range(0, len(active), batch):
            idx = active[c:c + batch]
            ids = pad_indices(idx, batch)
            k = jax.random.fold_in(key, max(s, 0))
            if s < 0:
                e0, d0 = jnp.asarray(init_errors[ids]), jnp.asarray(init_d[ids])
            elif s:
                e0, d0 = starts_of(k, jnp.asarray(ids + index_offset))
            else:
                e0, d0 = jnp.zeros((len(ids), K, n)), jnp.broadcast_to(d_mid, (len(ids), K, kd))
            m, e, d = run(states[ids], e0, d0)
            m, e, d = np.asarray(m)[:len(idx)], np.asarray(e)[:len(idx)], np.asarray(d)[:len(idx)]
            better = m < best_l[idx]
            best_l[idx[better]] = m[better]
            best_e[idx[better]] = e[better]
            best_d[idx[better]] = d[better]
            changed.append(idx[better])
            bar.update(len(idx))
        if stop_when_falsified or s == starts - 1:
            # replay the states whose signal changed (and, at the end, every unreplayed candidate)
            ch = np.concatenate(changed) if changed else np.zeros(0, np.int64)
            if s == starts - 1:
                ch = np.union1d(ch, np.flatnonzero((best_l <= 0) & np.isnan(rml)))
            confirmed[ch], rml[ch] = False, np.nan
            conf(ch)
    bar.close()
    return Falsification(np.asarray(states), best_l, best_e,
                         "adversarial (projected gradient)" + mode_label(state_dep, period), {}, dt,
                         disturbances=best_d if kd else np.empty((0,)), confirmed=confirmed, replay_min_l=rml,
                         replay_margin=replay_margin, controller_period=period)
