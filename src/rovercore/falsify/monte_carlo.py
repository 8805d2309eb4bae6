"""Monte Carlo falsification: uniform random errors (and disturbances) on every piece.

Its uniforms come from a hand-written counter hash evaluated inside the rollout loop:
jax.random's threefry (with one key per rollout and a (K, n) signal in memory) cost more
than the whole closed-loop step on a CPU. A registered kernel backend (``backends``) may
run the rollouts instead of JAX on the same stream; the chosen samples are then replayed
here.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from .._util import pad_indices, progress_bar
from ..controllers.base import check_at_state
from ..dynamics import admissible_bounds, check_controller_period, disturbance_count, loop_step, sample_bounds
from ..perception import as_error
from ..programs import program
from ..replay import REPLAY_MARGIN, check_replay_margin, confirm_candidates_into
from .backends import choose_kernel
from .result import Falsification, mode_label as _mode_label
from .simulate import clipped_control, loop_arrays, piece_arrays, piece_step, simulate

__all__ = ["monte_carlo"]


def _hash32(h):
    """A 32-bit integer mix (Wellons' lowbias32): counter -> well-spread bits, elementwise."""
    h = h ^ (h >> 16)
    h = h * jnp.uint32(0x7FEB352D)
    h = h ^ (h >> 15)
    h = h * jnp.uint32(0x846CA68B)
    return h ^ (h >> 16)


def _stream(seed, sid, j):
    """The counter base of (seed, state id, sample id): one 32-bit word per rollout."""
    h = _hash32(jnp.uint32(seed) * jnp.uint32(0x9E3779B9) + jnp.asarray(sid).astype(jnp.uint32))
    return _hash32(h ^ (jnp.asarray(j).astype(jnp.uint32) * jnp.uint32(0x85EBCA6B)))


def _uniform_pm1(base, k, n):
    """n uniforms on [-1, 1) (a 2^24 lattice) for step k of the rollout with counter base ``base``."""
    c = _hash32(base + jnp.asarray(k).astype(jnp.uint32) * jnp.uint32(n) + jnp.arange(n, dtype=jnp.uint32))
    return (c >> 8).astype(jnp.float32) * jnp.float32(2.0 / 16777216.0) - 1.0


_D_SALT = 0x68E31DA4  # separates the disturbance stream from the error stream of one rollout


def _disturbance(dynamics, base, k, kd):
    """d_k uniform in [d_lo, d_hi] (k,) from the counter stream of a rollout."""
    lo, hi = jnp.asarray(dynamics.d_lo, jnp.float32), jnp.asarray(dynamics.d_hi, jnp.float32)
    u = _uniform_pm1(_hash32(base ^ jnp.uint32(_D_SALT)), k, kd)
    return jnp.clip(lo + (u + 1.0) * 0.5 * (hi - lo), lo, hi)


def monte_carlo(dynamics, controller, error, failure, states, horizon: float, *, samples: int = 1000,
                dt: float = 0.01, seed: int = 0, batch: int = 32768, index_offset: int = 0,
                stop_when_falsified: bool = True, backend: str = "auto", speed_bound: bool = True,
                replay_margin: float = REPLAY_MARGIN, progress: bool = True,
                controller_period: float | None = None) -> Falsification:
    """Uniform random errors (and disturbances) on every piece; snapshots of the running
    minimum at 10^k samples, each snapshot's candidates replayed (``replay``).

    ``states`` (B, n); ``horizon`` and ``dt`` in s. ``stop_when_falsified``: a state whose
    witness is confirmed at a snapshot gets no more samples (it is proven unsafe; the
    confirmed sets at every snapshot are unchanged, only its min_l is then the minimum up
    to that snapshot).

    The error e_k of (state i, sample j) is a hash of (seed, index_offset + i, j, k) times
    the piece's admissible bound (``dynamics.admissible_bounds``), d_k (where the dynamics
    has Gd) another hash of the same counter mapped onto [d_lo, d_hi]; so a batch of states
    starting at ``index_offset`` gets exactly what the whole set would (batches on Dask
    agree with one serial run), and ``errors`` (B, K, n), ``disturbances`` (B, K, k), the
    signals of each state's best sample, reproduce its ``min_l`` through ``simulate``.
    Memory is O(states): the minimum runs over samples instead of keeping every sample's
    result (the signals are kept when B K n <= 5e7).

    ``backend``: "jax" (the compiled JAX rollout, any problem, any device); the name of a
    registered kernel (``backends.registered_kernels``; an error for problems it does not
    support); "auto" (default): the first registered kernel that supports the problem and
    is available on this device, else jax. With a kernel, each state's chosen sample (its
    lowest l in the kernel's rollouts) is replayed through ``simulate`` at every snapshot
    and min_l is that (the float32 loop all falsifiers share), and ``speed_bound`` lets the
    kernel stop rollouts that can no longer fail. A bound that is not finite and >= 0 on
    every piece is refused.

    A state-dependent bound (``rovercore.state_error``): the hash gives the direction w_k in
    [-1, 1]^n and the error is w_k times the bound along the sample's own trajectory
    (``dynamics.held_error``); ``controller_period`` Δ (s): the zero-order-hold loop
    (pieces of Δ, ``dt`` the RK4 substep, ``dynamics.loop_pieces``), e_k within the bound
    at the sampling instant. Either runs on JAX (a kernel backend takes a box per piece:
    ``choose_kernel`` refuses these modes) and ``errors`` then holds the errors the loop drew,
    which reproduce ``min_l`` through ``simulate`` up to float32 rounding.
    """
    states = jnp.asarray(states, jnp.float32)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    B, n = states.shape
    if B:  # a wrong output count or a missing state component: a clear error, not a shape error later
        check_at_state(controller, np.asarray(states[0]), dynamics)
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    replay_margin = check_replay_margin(replay_margin)
    period = check_controller_period(controller_period)
    err = as_error(error)
    state_dep = bool(getattr(err, "state_dependent", False))
    general = state_dep or period is not None
    if general:
        sched, ts, hs, sub = loop_arrays(horizon, dt, period)
    else:
        sched, ts, hs = piece_arrays(horizon, dt)
    K = sched.K
    kernel = choose_kernel(backend, dynamics, controller, failure, dt, error=err, controller_period=period)
    if state_dep:
        ebar = jnp.zeros((K, n), jnp.float32)  # unused: the bound is read along each trajectory
    else:
        ebar = jnp.asarray(admissible_bounds(error, sched, n) if period is None else sample_bounds(error, sched, n))
    if not bool(jnp.all(jnp.isfinite(ebar))):
        raise ValueError("the error bound is not finite on some piece of the horizon; fix the bound")
    pi = clipped_control(dynamics, controller)
    kd = disturbance_count(dynamics)

    def signal(sid, j):
        base = _stream(seed, sid, j)
        e = jax.vmap(lambda k: _uniform_pm1(base, k, n))(jnp.arange(K)) * ebar
        d = jax.vmap(lambda k: _disturbance(dynamics, base, k, kd))(jnp.arange(K)) if kd else \
            jnp.zeros((K, 0), jnp.float32)
        return e, d

    def one(x0, sid, j):
        # the errors are drawn inside the loop from a counter hash (no (K, n) signal in
        # memory, and several times cheaper than jax.random's threefry on a CPU)
        base = _stream(seed, sid, j)

        def body(carry, k):
            x, m = carry
            d = _disturbance(dynamics, base, k, kd) if kd else None
            x = loop_step(dynamics, pi, x, ts[k], hs[k], _uniform_pm1(base, k, n) * ebar[k], d)
            return (x, jnp.fmin(m, failure(x))), None

        (_, m), _ = jax.lax.scan(body, (x0, failure(x0)), jnp.arange(K))
        return m

    settings = (K, float(dt), float(horizon), int(seed), np.asarray(ebar).tobytes())
    if general:
        step = piece_step(dynamics, pi, failure, sub, err if state_dep else None)

        def loop(x0, sid, j):
            base = _stream(seed, sid, j)

            def body(carry, k):
                x, m = carry
                d = _disturbance(dynamics, base, k, kd) if kd else None
                w = _uniform_pm1(base, k, n)
                if state_dep:
                    x, lx, e = step(x, ts[k], hs[k], w, d)
                else:
                    e = w * ebar[k]
                    x, lx = step(x, ts[k], hs[k], e, d)
                return (x, jnp.fmin(m, lx)), (e, d if kd else jnp.zeros((0,), jnp.float32))

            (_, m), (es, ds) = jax.lax.scan(body, (x0, failure(x0)), jnp.arange(K))
            return m, es, ds

        one = lambda x0, sid, j: loop(x0, sid, j)[0]
        settings = settings + (period, state_dep)
        objects = (dynamics, controller, failure) + ((err,) if state_dep else ())
        signals_run = program("monte_carlo_signals_loop", objects, settings,
                              lambda: jax.jit(jax.vmap(lambda x0, sid, j: loop(x0, sid, j)[1:])))

        def signals_of(ids, js):
            ids, js = np.asarray(ids), np.asarray(js)
            if not len(ids):
                return np.zeros((0, K, n), np.float32), (np.zeros((0, K, kd), np.float32) if kd else None)
            # padded to a power of two: a few compiled shapes for the snapshots' varying candidate counts
            full = 1 << max(3, (len(ids) - 1).bit_length())
            i_p, j_p = pad_indices(ids, full), pad_indices(js, full)
            e, d = signals_run(states[i_p], jnp.asarray(i_p + index_offset), jnp.asarray(j_p))
            return np.asarray(e)[:len(ids)], (np.asarray(d)[:len(ids)] if kd else None)
    else:
        signals_run = program("monte_carlo_signals", (dynamics,), settings, lambda: jax.jit(jax.vmap(signal)))

        def signals_of(ids, js):
            e, d = signals_run(jnp.asarray(ids + index_offset), jnp.asarray(js))
            return np.asarray(e), (np.asarray(d) if kd else None)

    if kernel is not None:
        ebar64 = np.asarray(ebar, np.float64)
        _simulate_signal = lambda x0, e, d: simulate(dynamics, controller, failure, x0, e, dt, d if kd else None,
                                                     horizon=horizon)[0]
        # one float when every piece is dt long, else the (K,) lengths (the last piece shorter)
        lengths = float(dt) if np.allclose(sched.lengths, dt, rtol=1e-9, atol=0) else np.asarray(sched.lengths)
        states_np = np.asarray(states)
        run = lambda x, sid, j: kernel.minima(dynamics, controller, failure, x, sid, j, seed, ebar64, lengths,
                                              speed_bound)
        replay_run = program("monte_carlo_replay", (dynamics, controller, failure), settings,
                             lambda: jax.jit(jax.vmap(lambda x0, sid, j: _simulate_signal(x0, *signal(sid, j)))))

        def resimulate(idx, js):
            """min l of sample js of states idx, through ``simulate`` (padded shapes)."""
            res = np.empty(len(idx), np.float32)
            for c in range(0, len(idx), 4096):
                i, j = idx[c:c + 4096], js[c:c + 4096]
                pad = (1 << max(8, (len(i) - 1).bit_length())) - len(i)
                i_p, j_p = np.concatenate([i, np.repeat(i[-1:], pad)]), np.concatenate([j, np.repeat(j[-1:], pad)])
                res[c:c + len(i)] = np.asarray(replay_run(states[i_p], jnp.asarray(i_p + index_offset),
                                                          jnp.asarray(j_p)))[:len(i)]
            return res
    elif general:
        run = program("monte_carlo_loop", objects, settings, lambda: jax.jit(jax.vmap(one)))
    else:
        # one compiled program per problem (units of in_batches and repeated calls reuse it)
        run = program("monte_carlo", (dynamics, controller, failure), settings, lambda: jax.jit(jax.vmap(one)))

    marks = []
    N = 10
    while N < samples:
        marks.append(N)
        N *= 10
    marks.append(samples)
    min_l = np.full(B, np.inf, np.float64 if kernel is not None else np.float32)  # the chosen samples' minima
    # what is reported: with a kernel, those samples' replays through simulate
    reported = np.full(B, np.inf, np.float32) if kernel is not None else min_l
    best = np.zeros(B, np.int64)
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    replayed = np.full(B, -1, np.int64)  # the sample whose witness was replayed (-1: none)
    snaps, snap_conf = {}, {}
    bar = progress_bar(samples, progress, "Monte Carlo (samples)")
    j0 = 0
    for mark in marks:
        # between snapshots the set of states is fixed; a state confirmed falsified by a snapshot
        # gets no more samples when stop_when_falsified (the decision depends on its own samples
        # only, so batches of states still agree with one call)
        active = np.flatnonzero(~confirmed) if stop_when_falsified else np.arange(B)
        per_chunk = max(1, batch // max(1, len(active)))  # samples per call when all states fit
        if kernel is not None:
            per_chunk = -(-per_chunk // kernel.lanes) * kernel.lanes  # whole blocks of the kernel per state
        state_chunks = [active[c:c + batch] for c in range(0, len(active), batch)]
        j = j0
        while j < mark:
            j1 = min(j + per_chunk, mark)
            for sidx in state_chunks:
                S = j1 - j
                # state-major: the samples of one state are neighbours in the batch, so their
                # table lookups hit nearby memory
                if kernel is not None:
                    # each state's samples padded (repeating its last) to whole blocks of the
                    # kernel: a block then holds samples j0 + lanes a .. of one state whatever the
                    # batching, so its stop, and every result, is the same in any batch of states
                    Sp = -(-S // kernel.lanes) * kernel.lanes
                    st = np.repeat(sidx, Sp)
                    sm = np.tile(np.minimum(np.arange(j, j + Sp), j1 - 1), len(sidx))
                    out = run(states_np[st], st + index_offset, sm).reshape(len(sidx), Sp)[:, :S]
                else:
                    st = np.repeat(sidx, S)
                    sm = np.tile(np.arange(j, j1), len(sidx))
                    # pad to a power of two (a few compiled shapes, little wasted work)
                    pad = min(batch, 1 << max(10, (len(st) - 1).bit_length())) - len(st)
                    if pad > 0:
                        st = np.concatenate([st, np.repeat(st[-1:], pad)])
                        sm = np.concatenate([sm, np.repeat(sm[-1:], pad)])
                    out = np.asarray(run(states[st], jnp.asarray(st + index_offset), jnp.asarray(sm)))[:len(sidx) * S]
                    out = out.reshape(len(sidx), S)
                arg = out.argmin(1)
                m = out[np.arange(len(sidx)), arg]
                better = m < min_l[sidx]  # strict: the first sample reaching the minimum wins
                min_l[sidx[better]] = m[better]
                best[sidx[better]] = j + arg[better]
            bar.update(j1 - j)
            j = j1
        if kernel is not None:
            reported[active] = resimulate(active, best[active])
        # the candidates whose best sample is new since the last replay: confirm them
        todo = active[(reported[active] <= 0) & (replayed[active] != best[active])]
        confirmed[todo], rml[todo] = False, np.nan
        confirm_candidates_into(confirmed, rml, dynamics, controller, error, failure, np.asarray(states), reported,
                                lambda ids: signals_of(ids, best[ids]), dt=dt, horizon=horizon, margin=replay_margin,
                                idx=todo, controller_period=period)
        replayed[todo] = best[todo]
        snaps[mark] = reported.copy()
        snap_conf[mark] = confirmed.copy()
        j0 = mark
    bar.close()
    errs, dists = np.empty((0,)), np.empty((0,))
    if B * K * max(n, kd) <= 5e7:
        e, d = signals_of(np.arange(B), best)
        errs = e
        if kd:
            dists = d
    method = "monte carlo" + (f" ({kernel.description}{', speed-bound stop' if speed_bound else ''}; "
                              "chosen samples replayed through simulate)" if kernel is not None else " (jax)")
    method += _mode_label(state_dep, period)
    return Falsification(np.asarray(states), reported, errs, method, snaps, dt, disturbances=dists,
                         confirmed=confirmed, replay_min_l=rml, replay_margin=replay_margin,
                         snapshot_confirmed=snap_conf, controller_period=period)

