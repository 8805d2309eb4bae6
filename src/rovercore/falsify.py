"""Falsifiers: search for error signals that drive the closed loop into failure.

They give the other side of the answer: a state falsified here is proven unsafe (a
concrete trajectory enters {l <= 0}), so the true BRT contains it; the BRT of
verify() must then contain it too (soundness). They are vectorised over states and
samples in JAX; the error is held over each step (dt, default 0.01 s) and the state
follows the dynamics' exact flow when it has one (the Dubins car), else RK4.

* ``monte_carlo``: N rollouts per state with e drawn uniformly in the box at every
  step (the paper's baseline); running minima are reported at N = 10, 100, 1000, ...
  Its uniforms come from a hand-written counter hash evaluated inside the rollout
  loop: jax.random's threefry (with one key per rollout and a (K, n) signal in memory)
  cost more than the whole closed-loop step on a CPU, and 10^4 samples x 10^4 states
  x 500 steps is the paper's default. For a table controller on the Dubins car among
  ``failure_sets.Discs`` (the rover) it runs on the numba kernel of ``cpu_rollouts`` on
  CPUs (same random stream, chosen samples replayed here), 5-6x faster.
* ``adversarial``: projected-gradient descent on a soft minimum of l along the
  rollout over the whole error signal, from several random starts; stronger than
  sampling.
* ``value_guided``: the worst-case policy of the value function (``rollout`` policy
  "worst") from many states at once; cheap per state, so it runs on whole BRTs.

Both return the lowest l found per state and the error signal that achieved it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .errors import as_error
from .programs import program

__all__ = ["Falsification", "monte_carlo", "adversarial", "value_guided", "in_batches", "soundness_report",
           "simulate", "best_of"]


@dataclass(frozen=True)
class Falsification:
    """Per-state results: ``min_l`` (B,), ``errors`` (B, K, n) achieving it, snapshots."""

    states: np.ndarray
    min_l: np.ndarray
    errors: np.ndarray
    method: str
    snapshots: dict = field(default_factory=dict)
    dt: float = 0.01

    @property
    def falsified(self) -> np.ndarray:
        return self.min_l <= 0


def best_of(*runs: Falsification) -> Falsification:
    """Per state, the lowest min_l of several falsifiers on the same states, with the signal
    that achieved it (every run must have kept its errors, or none)."""
    if not runs:
        raise ValueError("best_of needs at least one Falsification")
    for r in runs[1:]:
        if r.states.shape != runs[0].states.shape or not np.array_equal(r.states, runs[0].states):
            raise ValueError("best_of: the falsifications were run on different states")
    m = np.stack([r.min_l for r in runs])
    pick = np.argmin(np.where(np.isnan(m), np.inf, m), axis=0)  # the first run wins ties
    B = len(pick)
    errs = np.empty((0,))
    if all(r.errors.shape[:1] == (B,) for r in runs):
        errs = np.stack([r.errors for r in runs])[pick, np.arange(B)]
    return Falsification(runs[0].states, m[pick, np.arange(B)], errs,
                         " + ".join(dict.fromkeys(r.method for r in runs)), {}, runs[0].dt)


def _closed_loop_step(dynamics, controller):
    """x_{k+1} from x_k and the error e_k held over the step (``ControlAffineDynamics.step``:
    the exact flow when the dynamics has one, else RK4)."""
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)

    def step(x, e, dt):
        return dynamics.step(x, jnp.clip(controller.one(x + e), u_lo, u_hi), dt)

    return step


def simulate(dynamics, controller, failure, x0, errors, dt: float):
    """min over the rollout of l, for one state x0 (n,) and an error signal (K, n). Traceable."""
    step = _closed_loop_step(dynamics, controller)

    def body(carry, e):
        x, m = carry
        x = step(x, e, dt)
        lx = failure(x)
        # fmin: a rollout that leaves the controller's domain (NaN from there on) keeps
        # the collision it may have had before
        return (x, jnp.fmin(m, lx)), lx

    (_, m), ls = jax.lax.scan(body, (x0, failure(x0)), errors)
    return m, ls


def trajectories(dynamics, controller, x0s, duration: float, dt: float, errors=None):
    """Closed-loop states (B, K + 1, n) from starts x0s (B, n) over K = duration / dt steps,
    with perfect estimation or the error signals ``errors`` (B, K, n) held over each step;
    the dynamics' exact flow when it has one, else RK4. Batched, compiled."""
    x0s = jnp.asarray(x0s, jnp.float32)
    if x0s.ndim != 2:
        raise ValueError(f"x0s must be (B, n), got {x0s.shape}")
    if duration <= 0 or dt <= 0:
        raise ValueError(f"duration and dt must be > 0, got {duration} and {dt}")
    K = int(round(duration / dt))
    if errors is None:
        errors = jnp.zeros((x0s.shape[0], K, x0s.shape[1]), jnp.float32)
    errors = jnp.asarray(errors, jnp.float32)
    if errors.shape != (x0s.shape[0], K, x0s.shape[1]):
        raise ValueError(f"errors must be (B, K, n) = {(x0s.shape[0], K, x0s.shape[1])}, got {errors.shape}")

    def rollouts(ctrl, x0s, errors):
        step = _closed_loop_step(dynamics, ctrl)

        def one(x0, es):
            def body(x, e):
                x = step(x, e, dt)
                return x, x

            return jnp.concatenate([x0[None], jax.lax.scan(body, x0, es)[1]], 0)

        return jax.vmap(one)(x0s, errors)

    leaves, treedef = jax.tree_util.tree_flatten(controller)
    if len(leaves) == 1 and leaves[0] is controller:  # not a pytree (a table): a constant of the program
        run = program("trajectories", (dynamics, controller), (K, float(dt)),
                      lambda: jax.jit(lambda x, e: rollouts(controller, x, e)))
        return np.asarray(run(x0s, errors))
    # a pytree controller (an MLP) is an argument: new weights (DAgger's rounds) reuse the program
    run = program("trajectories", (dynamics,), (K, float(dt), treedef), lambda: jax.jit(rollouts))
    return np.asarray(run(controller, x0s, errors))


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


def _ebar_schedule(error, K, dt, n):
    err = as_error(error)
    return jnp.stack([jnp.asarray(err(k * dt), jnp.float32) for k in range(K)]) if not err.time_invariant \
        else jnp.broadcast_to(jnp.asarray(err(0.0), jnp.float32), (K, n))


def monte_carlo(dynamics, controller, error, failure, states, horizon: float, *, samples: int = 1000,
                dt: float = 0.01, seed: int = 0, batch: int = 32768, index_offset: int = 0,
                stop_when_falsified: bool = True, backend: str = "auto", speed_bound: bool = True,
                progress: bool = True) -> Falsification:
    """Uniform random errors at every step; snapshots of the running minimum at 10^k samples.

    ``stop_when_falsified``: a state whose running minimum is <= 0 at a snapshot gets no more
    samples (it is proven unsafe; the falsified counts at every snapshot are unchanged, only
    its min_l is then the minimum up to that snapshot, still <= 0).

    The error e_k of (state i, sample j) is a hash of (seed, index_offset + i, j, k), so a
    batch of states starting at ``index_offset`` gets exactly what the whole set would
    (batches on Dask agree with one serial run), and ``errors`` (B, K, n), the signal of
    each state's best sample, reproduces its ``min_l`` through ``simulate``. Memory is
    O(states): the minimum runs over samples instead of keeping every sample's result.

    ``backend``: "jax" (the compiled JAX rollout, any problem, any device); "numba" (the CPU
    kernel of ``cpu_rollouts``: a table controller on the Dubins car among
    ``failure_sets.Discs``, about 3x faster on a CPU, 5-6x with ``speed_bound``; an error
    for other problems); "auto"
    (default): numba where it applies, is installed and JAX runs on the CPU, else jax.
    With numba, each state's chosen sample (its lowest l in the kernel's float64 rollouts) is
    replayed through ``simulate`` at every snapshot and min_l is that replay (the float32
    closed loop all falsifiers share; a falsified state's saved signal reaches l <= 0 there),
    and ``speed_bound`` stops rollouts that can no longer reach a disc (falsified counts
    unchanged; see ``cpu_rollouts``). ``Falsification.method`` names the backend.
    """
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    K = int(round(horizon / dt))
    if K <= 0 or samples < 1:
        raise ValueError(f"need horizon >= dt ({dt} s) and samples >= 1, got {horizon}, {samples}")
    kernel = _mc_backend(backend, dynamics, controller, failure, dt)
    ebar = _ebar_schedule(error, K, dt, n)
    step = _closed_loop_step(dynamics, controller)

    def signal(sid, j):
        base = _stream(seed, sid, j)
        return jax.vmap(lambda k: _uniform_pm1(base, k, n))(jnp.arange(K)) * ebar

    def one(x0, sid, j):
        # the errors are drawn inside the loop from a counter hash (no (K, n) signal in
        # memory, and several times cheaper than jax.random's threefry on a CPU)
        base = _stream(seed, sid, j)

        def body(carry, k):
            x, m = carry
            x = step(x, _uniform_pm1(base, k, n) * ebar[k], dt)
            return (x, jnp.fmin(m, failure(x))), None

        (_, m), _ = jax.lax.scan(body, (x0, failure(x0)), jnp.arange(K))
        return m

    settings = (K, float(dt), int(seed), np.asarray(ebar).tobytes())
    if kernel:
        from . import cpu_rollouts

        ebar64 = np.asarray(ebar, np.float64)
        states_np = np.asarray(states)
        run = lambda x, sid, j: cpu_rollouts.minima(dynamics, controller, failure, x, sid, j, seed, ebar64, dt,
                                                    speed_bound)
        replay_run = program("monte_carlo_replay", (dynamics, controller, failure), settings,
                             lambda: jax.jit(jax.vmap(lambda x0, sid, j: simulate(
                                 dynamics, controller, failure, x0, signal(sid, j), dt)[0])))

        def replay(idx, js):
            """min l of sample js of states idx, through ``simulate`` (padded shapes)."""
            res = np.empty(len(idx), np.float32)
            for c in range(0, len(idx), 4096):
                i, j = idx[c:c + 4096], js[c:c + 4096]
                pad = (1 << max(8, (len(i) - 1).bit_length())) - len(i)
                i_p, j_p = np.concatenate([i, np.repeat(i[-1:], pad)]), np.concatenate([j, np.repeat(j[-1:], pad)])
                res[c:c + len(i)] = np.asarray(replay_run(states[i_p], jnp.asarray(i_p + index_offset),
                                                          jnp.asarray(j_p)))[:len(i)]
            return res
    else:
        # one compiled program per problem (units of in_batches and repeated calls reuse it)
        run = program("monte_carlo", (dynamics, controller, failure), settings, lambda: jax.jit(jax.vmap(one)))

    marks = []
    N = 10
    while N < samples:
        marks.append(N)
        N *= 10
    marks.append(samples)
    min_l = np.full(B, np.inf, np.float64 if kernel else np.float32)  # the chosen samples' minima
    # what is reported: with the kernel, those samples' replays through simulate
    reported = np.full(B, np.inf, np.float32) if kernel else min_l
    best = np.zeros(B, np.int64)
    snaps = {}
    bar = _bar(samples, progress, "Monte Carlo (samples)")
    j0 = 0
    for mark in marks:
        # between snapshots the set of states is fixed; a state falsified by a snapshot gets no
        # more samples when stop_when_falsified (the decision depends on its own samples only,
        # so batches of states still agree with one call)
        active = np.flatnonzero(reported > 0) if stop_when_falsified else np.arange(B)
        per_chunk = max(1, batch // max(1, len(active)))  # samples per call when all states fit
        if kernel:
            per_chunk = -(-per_chunk // cpu_rollouts.LANES) * cpu_rollouts.LANES  # whole blocks of the kernel per state
        state_chunks = [active[c:c + batch] for c in range(0, len(active), batch)]
        j = j0
        while j < mark:
            j1 = min(j + per_chunk, mark)
            for sidx in state_chunks:
                S = j1 - j
                # state-major: the samples of one state are neighbours in the batch, so their
                # table lookups hit nearby memory
                if kernel:
                    # each state's samples padded (repeating its last) to whole blocks of the
                    # kernel: a block then holds samples j0 + 32 a .. of one state whatever the
                    # batching, so its stop, and every result, is the same in any batch of states
                    Sp = -(-S // cpu_rollouts.LANES) * cpu_rollouts.LANES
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
        if kernel:
            reported[active] = replay(active, best[active])
        snaps[mark] = reported.copy()
        j0 = mark
    bar.close()
    errs = np.asarray(jax.jit(jax.vmap(signal))(jnp.arange(B) + index_offset, jnp.asarray(best))) \
        if B * K * n <= 5e7 else np.empty((0,))
    method = "monte carlo" + (f" (numba CPU kernel{', speed-bound stop' if speed_bound else ''}; "
                              "chosen samples replayed through simulate)" if kernel else " (jax)")
    return Falsification(np.asarray(states), reported, errs, method, snaps, dt)


def _mc_backend(backend, dynamics, controller, failure, dt) -> bool:
    """True when monte_carlo runs on the numba kernel (see its ``backend``)."""
    from . import cpu_rollouts

    if backend not in ("auto", "jax", "numba"):
        raise ValueError(f"backend must be 'auto', 'jax' or 'numba', got {backend!r}")
    if backend == "jax":
        return False
    why = cpu_rollouts.unsupported_reason(dynamics, controller, failure, dt)
    if backend == "numba":
        if why is not None:
            raise ValueError(f"backend='numba' cannot run this problem: {why}; use backend='jax' (or 'auto')")
        try:
            import numba  # noqa: F401
        except ImportError as exc:
            raise ValueError("backend='numba' needs numba (pip install numba), or use backend='jax'") from exc
        return True
    return why is None and cpu_rollouts.available()


def adversarial(dynamics, controller, error, failure, states, horizon: float, *, starts: int = 4,
                iterations: int = 100, dt: float = 0.01, seed: int = 0, temperature: float = 0.05,
                step_size: float = 0.2, batch: int = 256, index_offset: int = 0,
                stop_when_falsified: bool = True, init_errors=None, progress: bool = True) -> Falsification:
    """Projected gradient on a soft minimum of l along the rollout, multi-start.

    ``init_errors`` (B, K, n): one more start, searched first, from these signals (clipped
    to the box), e.g. the value function's worst case from ``value_guided(keep_errors=True)``.

    The error signal is parametrised per step, e_k in [-ebar_k, ebar_k] (projection by
    clipping); the update is a normalised (sign) gradient step of ``step_size`` times
    the box half-width. The reported min l is the hard minimum of the final signal.
    Start s of state i is drawn from a key of (seed, s, index_offset + i), so batches of
    states agree with one run over all of them. ``stop_when_falsified``: a state with
    min l <= 0 after a start gets no further starts (its min_l is then that witness's), and
    a seed of ``init_errors`` that already reaches l <= 0 is kept as it is, unsearched.
    """
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    K = int(round(horizon / dt))
    ebar = _ebar_schedule(error, K, dt, n)
    safe_ebar = jnp.where(ebar > 0, ebar, 1.0)

    def soft(x0, e):
        _, ls = simulate(dynamics, controller, failure, x0, e, dt)
        return -temperature * jax.nn.logsumexp(-ls / temperature)

    grad = jax.grad(soft, argnums=1)

    @jax.jit
    def optimise(x0, e0):
        def it(e, _):
            g = grad(x0, e)
            e = jnp.clip(e - step_size * ebar * jnp.sign(g), -ebar, ebar)
            return e, None

        e, _ = jax.lax.scan(it, e0, None, length=iterations)
        # also try the bang-bang signal of the final iterate (errors at the box faces), and keep
        # the start itself if the search made it worse (a seeded start is never lost)
        e_bang = jnp.sign(e / safe_ebar) * ebar
        cands = jnp.stack([e, e_bang, e0])
        ms = jax.vmap(lambda c: simulate(dynamics, controller, failure, x0, c, dt)[0])(cands)
        b = jnp.argmin(jnp.where(jnp.isnan(ms), jnp.inf, ms))  # ties: the first (the searched signal)
        return ms[b], cands[b]

    # one compiled program per problem and settings: in_batches units and repeated calls reuse it
    settings = (K, float(dt), int(iterations), float(step_size), float(temperature), np.asarray(ebar).tobytes())
    problem = (dynamics, controller, failure)
    run = program("adversarial", problem, settings, lambda: jax.jit(jax.vmap(optimise)))
    key = jax.random.PRNGKey(seed)
    starts_of = program("adversarial_starts", (), settings, lambda: jax.jit(jax.vmap(
        lambda k, i: jax.random.uniform(jax.random.fold_in(k, i), (K, n), minval=-1.0, maxval=1.0) * ebar,
        in_axes=(None, 0))))
    best_l = np.full(B, np.inf, np.float32)
    best_e = np.zeros((B, K, n), np.float32)
    if init_errors is not None:
        init_errors = np.asarray(init_errors, np.float32)
        if init_errors.shape != (B, K, n):
            raise ValueError(f"init_errors must be (B, K, n) = {(B, K, n)}, got {init_errors.shape}")
        if not np.all(np.isfinite(init_errors)):
            raise ValueError("init_errors contain non-finite values")
        init_errors = np.clip(init_errors, -np.asarray(ebar), np.asarray(ebar))
        if stop_when_falsified:
            # a seed that already reaches failure is a witness as it is: no search from it
            # (the search keeps its start among the candidates, so the falsified set is the same)
            hard = program("adversarial_seeds", problem, (float(dt),), lambda: jax.jit(jax.vmap(
                lambda x0, e: simulate(dynamics, controller, failure, x0, e, dt)[0])))
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = _padded(ids, batch)
                m = np.asarray(hard(states[full], jnp.asarray(init_errors[full])))[:len(ids)]
                hit = ids[m <= 0]
                best_l[hit], best_e[hit] = m[m <= 0], init_errors[hit]
    first = -1 if init_errors is not None else 0
    bar = _bar((starts - first) * B, progress, "adversarial search (state-starts)")
    for s in range(first, starts):
        # a state falsified by an earlier start (or by its seed) is proven unsafe: no more starts for it
        active = np.flatnonzero(best_l > 0) if stop_when_falsified else np.arange(B)
        bar.update(B - len(active))
        for c in range(0, len(active), batch):
            idx = active[c:c + batch]
            ids = _padded(idx, batch)
            k = jax.random.fold_in(key, max(s, 0))
            e0 = jnp.asarray(init_errors[ids]) if s < 0 else starts_of(k, jnp.asarray(ids + index_offset)) if s \
                else jnp.zeros((len(ids), K, n))
            m, e = run(states[ids], e0)
            m, e = np.asarray(m)[:len(idx)], np.asarray(e)[:len(idx)]
            better = m < best_l[idx]
            best_l[idx[better]] = m[better]
            best_e[idx[better]] = e[better]
            bar.update(len(idx))
    bar.close()
    return Falsification(np.asarray(states), best_l, best_e, "adversarial (projected gradient)", {}, dt)


def value_guided(dynamics, controller, error, failure, states, verification, horizon: float | None = None, *,
                 dt: float = 0.01, batch: int = 2048, search: bool | None = None, keep_errors: bool = False,
                 progress: bool = True) -> Falsification:
    """Roll out the value function's worst-case error policy from each state (batched).

    At forward time t the error is the corner of the box (plus, for non-monotone
    controllers, a short projected-gradient search) minimising grad V . f with V at
    time to go ``horizon - t``. ``horizon`` may be shorter than the verification's only
    for a time-invariant error bound (then V at a time to go does not depend on the
    horizon it came from). The signals (B, K, n) are kept only with ``keep_errors`` (they
    would not fit for whole BRTs; e.g. to seed ``adversarial(init_errors=)``);
    ``rollout(..., policy="worst")`` from a state reproduces its trajectory.
    """
    from .rollout import _make_scan

    err = as_error(error)
    T = float(verification.horizon if horizon is None else horizon)
    if T > verification.horizon + 1e-9:
        raise ValueError(f"horizon {T} s is longer than the verification's ({verification.horizon} s)")
    if abs(T - verification.horizon) > 1e-9 and not err.time_invariant:
        raise ValueError("a horizon other than the verification's needs a time-invariant error bound")
    if not callable(failure):
        raise ValueError("value_guided needs the failure function l(x) as a callable")
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    K = int(round(T / dt))
    if K <= 0:
        raise ValueError(f"horizon ({T} s) must be at least one step dt = {dt} s")
    from .rollout import saved_slice_indices

    vf = verification.value
    grads = vf.gradients
    idx = jnp.asarray(saved_slice_indices(vf.times, np.arange(K) * dt, T), jnp.int32)
    ebar = _ebar_schedule(err, K, dt, n)
    keys = jax.random.split(jax.random.PRNGKey(0), K)
    if search is None:
        search = not getattr(controller, "monotone", False)
    from .controllers.tabulated import TabulatedController

    # for a table the scan searches the box exactly (boxes up to the largest of the horizon)
    scan = _make_scan(dynamics, controller, failure, "worst", dt, vf.grid, n, search,
                      ebar_max=np.asarray(ebar).max(0))
    def one(x0, grads):  # grads an argument: a closure constant would be embedded in the program
        out = scan(x0, ebar, idx, keys, grads)
        # fmin: a rollout that leaves the controller's domain (NaN) keeps an earlier collision
        return jnp.fmin(failure(x0), jnp.nanmin(out[4])), (out[3] if keep_errors else jnp.zeros((0,)))

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    min_l = np.empty(B, np.float32)
    errs = np.zeros((B, K, n) if keep_errors else (0,), np.float32)
    chunks = range(0, B, batch)
    bar = _bar(len(chunks), progress, "value-guided falsifier")
    for c in chunks:
        ids = np.arange(c, min(c + batch, B))
        full = _padded(ids, batch)
        m, e = run(states[full], grads)
        min_l[ids] = np.asarray(m)[:len(ids)]
        if keep_errors:
            errs[ids] = np.asarray(e)[:len(ids)]
        bar.update(1)
    bar.close()
    how = "exact table extremes over the box" if isinstance(controller, TabulatedController) else \
        "corners" + (" + gradient search" if search else "")
    return Falsification(np.asarray(states), min_l, errs, f"value-guided worst case ({how})", {}, dt)


def _batch_unit(method, offset, states, dynamics, controller, error, failure, horizon, options, init_errors=None):
    """One unit of ``in_batches``: a falsifier on a batch of states (global offset)."""
    fn = {"monte_carlo": monte_carlo, "adversarial": adversarial}[method]
    if init_errors is not None:
        options = {**options, "init_errors": init_errors}
    r = fn(dynamics, controller, error, failure, np.asarray(states, np.float32), horizon, index_offset=offset,
           progress=False, **options)
    return {"min_l": r.min_l, "errors": r.errors, "method": np.asarray(r.method),
            **{f"snap_{k}": v for k, v in r.snapshots.items()}}


def in_batches(method: str, dynamics, controller, error, failure, states, horizon: float, *,
               states_per_unit: int = 2048, scheduler: str = "auto", run_dir: str | None = None, key: str = "",
               resume: bool = False, progress: bool = True, **options) -> Falsification:
    """``monte_carlo`` or ``adversarial`` over batches of states as units of
    ``rovercore.parallel.run_units`` (in-process, a local Dask cluster or a remote one).

    The result equals one serial call on all states (the random signals are keyed by
    the global state index). ``options`` go to the falsifier (samples, dt, seed, ...).
    Unit files go to ``<run_dir>/units/<method>-NNNNN.npz`` when run_dir is given.
    """
    from . import parallel

    if method not in ("monte_carlo", "adversarial"):
        raise ValueError(f"method must be 'monte_carlo' or 'adversarial', got {method!r}")
    if states_per_unit < 1:
        raise ValueError(f"states_per_unit must be >= 1, got {states_per_unit}")
    states = np.asarray(states, np.float32)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    starts = range(0, len(states), states_per_unit)
    init = options.pop("init_errors", None)  # per state: split with the states
    units = [parallel.Unit(f"{method}-{i:05d}", {"offset": int(c), "states": states[c:c + states_per_unit],
                                                 **({} if init is None else
                                                    {"init_errors": np.asarray(init[c:c + states_per_unit])})})
             for i, c in enumerate(starts)]
    shared = {"method": method, "dynamics": dynamics, "controller": controller, "error": error,
              "failure": failure, "horizon": float(horizon), "options": options}
    # the numba kernel already runs on every core: "auto" keeps its units in this process (a local
    # cluster on the same cores would only add its start-up and a compile per worker)
    threaded = method == "monte_carlo" and _mc_backend(options.get("backend", "auto"), dynamics, controller, failure,
                                                       float(options.get("dt", 0.01)))
    res = parallel.run_units(_batch_unit, units, run_dir, key=key, shared=shared, scheduler=scheduler,
                             resume=resume, progress=progress, desc=method.replace("_", " "),
                             min_cluster_units=1 << 30 if threaded else 4)
    res.raise_failed()
    parts = [res.results[u.name] for u in units]
    min_l = np.concatenate([p["min_l"] for p in parts])
    errs = [p["errors"] for p in parts]
    errors = np.concatenate(errs) if all(e.ndim == 3 for e in errs) else np.empty((0,))
    snaps = {int(k[5:]): np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("snap_")}
    # the falsifier's own label (which Monte Carlo backend ran); unit files written before it was kept lack it
    labels = sorted({str(p["method"]) for p in parts if "method" in p})
    label = " / ".join(labels) if labels else "monte carlo" if method == "monte_carlo" else \
        "adversarial (projected gradient)"
    return Falsification(states, min_l, errors, label, dict(sorted(snaps.items())), float(options.get("dt", 0.01)))


def soundness_report(verification, falsified: Falsification, *, t: float = 0.0, margin: float | None = None) -> dict:
    """Compare a BRT with a falsifier on the same states.

    ``falsified_outside_brt``: states with a real failing trajectory whose V exceeds
    ``margin`` (must be 0: the BRT is sound up to the grid's numerical error);
    ``brt_not_falsified``: BRT states no trajectory was found for (what is unknown).
    The default margin is local: one cell diagonal times |grad V| at each state (the
    value change across one cell, the order of the grid's numerical error); its
    largest value is reported.
    """
    from .value import node_gradient

    v = np.asarray(verification.at(falsified.states, t, out_of_bounds="nan"))
    if margin is None:
        vf = verification.value
        slice_ = np.asarray(vf._slice(t - verification.horizon))
        g = np.asarray(vf.grid.interpolate(node_gradient(vf.grid, slice_), falsified.states, out_of_bounds="nan"))
        margin = math.hypot(*vf.grid.spacing) * np.linalg.norm(g, axis=-1)
    margin = np.broadcast_to(np.asarray(margin, float), v.shape)
    # a NaN margin (no gradient there) is no margin: a NaN would compare as "not outside"
    margin = np.where(np.isfinite(margin), margin, 0.0)
    fals = falsified.falsified
    in_brt = v <= 0
    return {
        "states": int(len(v)),
        "falsified": int(fals.sum()),
        "in_brt": int(in_brt.sum()),
        "falsified_outside_brt": int((fals & (v > margin)).sum()),
        # states off the value function's grid (V is NaN there): neither inside nor outside
        "falsified_off_grid": int((fals & ~np.isfinite(v)).sum()),
        "falsified_outside_brt_without_margin": int((fals & ~in_brt).sum()),
        "brt_not_falsified": int((in_brt & ~fals).sum()),
        "margin": float(np.max(margin)) if margin.size else 0.0,
        "margin_rule": "one cell diagonal x |grad V| at the state" if margin.ndim and margin.size > 1
        and not np.all(margin == margin.flat[0]) else "given",
        "method": falsified.method,
    }


class _NoBar:
    def update(self, k):
        pass

    def close(self):
        pass


def _padded(ids, batch: int):
    """ids (at most ``batch``) with the last repeated up to length ``batch``: one compiled
    shape for every chunk of a batched program (the caller drops the repeats)."""
    pad = batch - len(ids)
    return np.concatenate([ids, np.repeat(ids[-1:], pad)]) if pad else ids


def _bar(total, enabled, desc):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, delay=2.0, leave=False)
