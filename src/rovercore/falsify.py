"""Falsifiers: search for error signals that drive the closed loop into failure.

They give the other side of the answer: a state falsified here is proven unsafe (a
concrete, admissible signal drives the loop into {l <= 0}), so the true BRT contains it;
the BRT of verify() must then contain it too (soundness).

The loop they simulate is the one verify() analyses (docs/concepts/closed_loop.md):
e_k and d_k held over pieces [t_k, t_{k+1}) of length dt (``dynamics.piece_schedule``: the
last piece ends at the horizon exactly), |e_k| within ``dynamics.admissible_bounds`` (the
bound at every instant of the piece), u = clip(pi(x + e_k)) re-evaluated at every RK4
stage and f0, G, Gd read at the stages' forward times (``dynamics.loop_step``, one step
per piece, float32). l is checked at the piece ends; min l <= 0 is a candidate, and a
candidate is falsified only when ``replay`` (float64 RK4 with many substeps, an error
estimate from two resolutions, admissibility on a dense sampling of each piece) confirms
min l <= -margin. Every falsifier confirms its candidates (``Falsification.confirmed``).

* ``monte_carlo``: N rollouts per state with e (and d, where the dynamics has Gd) drawn
  uniformly in their boxes on every piece; running minima are reported at N = 10, 100, ...
  Its uniforms come from a hand-written counter hash evaluated inside the rollout
  loop: jax.random's threefry (with one key per rollout and a (K, n) signal in memory)
  cost more than the whole closed-loop step on a CPU. For a table controller on the Dubins
  car among ``failure_sets.Discs`` (the rover) it runs on the numba kernel of
  ``cpu_rollouts`` on CPUs (same random stream, chosen samples replayed here).
* ``adversarial``: projected-gradient descent on a soft minimum of l along the
  rollout over the whole error (and disturbance) signal, from several random starts.
* ``value_guided``: the worst-case policy of the value function (``rollout`` policy
  "worst": e from the box, d = worst_disturbance) from many states at once.

All return the lowest l found per state, the signals that achieved it and the replay's
verdict.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .dynamics import admissible_bounds, loop_step, piece_schedule
from .perception import as_error, error_bound
from .programs import program

__all__ = ["Falsification", "Replay", "monte_carlo", "adversarial", "value_guided", "in_batches",
           "soundness_report", "simulate", "replay", "best_of", "REPLAY_MARGIN"]

REPLAY_MARGIN = 1e-6  # default replay margin, in l's units: confirmed iff replay min l <= -(margin + estimate)


def _empty():
    return np.empty((0,))


@dataclass(frozen=True)
class Falsification:
    """Per-state results over B states.

    ``min_l`` (B,): the falsifier's own lowest l (float32 loop, l at piece ends);
    ``errors`` (B, K, n) and ``disturbances`` (B, K, k) achieving it (shape (0,) when not
    kept, or, for disturbances, when the dynamics has none); ``confirmed`` (B,) bool: the
    independent ``replay`` confirmed the witness (replay min l <= -(margin + its error
    estimate)); ``replay_min_l`` (B,): the replay's min l (NaN where no candidate was
    replayed); ``replay_margin``: the margin used. ``snapshots``: N -> min_l after N
    samples (Monte Carlo), ``snapshot_confirmed``: N -> confirmed after N samples.
    Built without ``confirmed``, nothing is falsified (no witness was confirmed).
    """

    states: np.ndarray
    min_l: np.ndarray
    errors: np.ndarray
    method: str
    snapshots: dict = field(default_factory=dict)
    dt: float = 0.01
    disturbances: np.ndarray = field(default_factory=_empty)
    confirmed: np.ndarray | None = None
    replay_min_l: np.ndarray | None = None
    replay_margin: float = REPLAY_MARGIN
    snapshot_confirmed: dict = field(default_factory=dict)

    def __post_init__(self):
        B = len(np.asarray(self.min_l))
        c = np.zeros(B, bool) if self.confirmed is None else np.asarray(self.confirmed, bool)
        r = np.full(B, np.nan) if self.replay_min_l is None else np.asarray(self.replay_min_l, float)
        if c.shape != (B,) or r.shape != (B,):
            raise ValueError(f"confirmed and replay_min_l must have shape ({B},), got {c.shape} and {r.shape}")
        object.__setattr__(self, "confirmed", c)
        object.__setattr__(self, "replay_min_l", r)

    @property
    def falsified(self) -> np.ndarray:
        """(B,) bool: min_l <= 0 and the replay confirmed it."""
        return (np.asarray(self.min_l) <= 0) & self.confirmed

    @property
    def candidates(self) -> np.ndarray:
        """(B,) bool: min_l <= 0 (the falsifier's own loop), confirmed or not."""
        return np.asarray(self.min_l) <= 0

    def falsified_at(self, samples: int) -> np.ndarray:
        """(B,) bool: falsified (and confirmed) within the first ``samples`` (a snapshot)."""
        return (np.asarray(self.snapshots[samples]) <= 0) & np.asarray(self.snapshot_confirmed[samples], bool)


def best_of(*runs: Falsification) -> Falsification:
    """Per state, a confirmed witness when a run has one (the lowest min_l among those), else
    the lowest min_l, with its signals and replay (every run must have kept its errors, or
    none; the same for disturbances)."""
    if not runs:
        raise ValueError("best_of needs at least one Falsification")
    for r in runs[1:]:
        if r.states.shape != runs[0].states.shape or not np.array_equal(r.states, runs[0].states):
            raise ValueError("best_of: the falsifications were run on different states")
    m = np.stack([r.min_l for r in runs]).astype(float)
    fals = np.stack([r.falsified for r in runs])
    m_eff = np.where(np.isnan(m), np.inf, m)
    # the first run wins ties
    pick = np.where(fals.any(0), np.argmin(np.where(fals, m_eff, np.inf), axis=0), np.argmin(m_eff, axis=0))
    B = len(pick)
    cols = np.arange(B)

    def stacked(name):
        arrs = [getattr(r, name) for r in runs]
        if all(a.ndim == 3 and a.shape[0] == B for a in arrs) and len({a.shape for a in arrs}) == 1:
            return np.stack(arrs)[pick, cols]
        return np.empty((0,))

    return Falsification(runs[0].states, np.stack([r.min_l for r in runs])[pick, cols], stacked("errors"),
                         " + ".join(dict.fromkeys(r.method for r in runs)), {}, runs[0].dt,
                         disturbances=stacked("disturbances"),
                         confirmed=np.stack([r.confirmed for r in runs])[pick, cols],
                         replay_min_l=np.stack([r.replay_min_l for r in runs])[pick, cols],
                         replay_margin=max(r.replay_margin for r in runs))


def _control(dynamics, controller):
    """x_hat (n,) -> clip(pi(x_hat), u_lo, u_hi)."""
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)
    return lambda xh: jnp.clip(controller.one(xh), u_lo, u_hi)


def _pieces(horizon, dt, K=None):
    """The schedule of [0, horizon] and its starts and lengths as float32 arrays (K,)."""
    sched = piece_schedule(horizon, dt)
    if K is not None and sched.K != K:
        raise ValueError(f"the signal has {K} pieces; a horizon of {horizon} s at dt = {dt} s has {sched.K}")
    return sched, jnp.asarray(sched.starts, jnp.float32), jnp.asarray(sched.lengths, jnp.float32)


def _kd(dynamics) -> int:
    return 0 if dynamics.Gd is None else int(np.asarray(dynamics.d_lo).shape[0])


def simulate(dynamics, controller, failure, x0, errors, dt: float, disturbances=None, horizon: float | None = None):
    """(min l, l at t_1 .. t_K) of the loop from one state x0 (n,) under the error signal
    ``errors`` (K, n) and, where the dynamics has Gd, ``disturbances`` (K, k) (None: d = 0
    clipped into its box). The pieces are those of ``horizon`` (default K dt) at dt: one
    ``loop_step`` each. Traceable; float32."""
    K = errors.shape[0]
    T = K * float(dt) if horizon is None else float(horizon)
    _, ts, hs = _pieces(T, dt, K)
    pi = _control(dynamics, controller)
    kd = _kd(dynamics)
    if kd and disturbances is None:
        disturbances = jnp.broadcast_to(jnp.clip(jnp.zeros(kd), dynamics.d_lo, dynamics.d_hi), (K, kd))
    ds = disturbances if kd else jnp.zeros((K, 0), jnp.float32)

    def body(carry, inp):
        x, m = carry
        e, d, t, h = inp
        x = loop_step(dynamics, pi, x, t, h, e, d if kd else None)
        lx = failure(x)
        # fmin: a rollout that leaves the controller's domain (NaN from there on) keeps
        # the collision it may have had before
        return (x, jnp.fmin(m, lx)), lx

    (_, m), ls = jax.lax.scan(body, (x0, failure(x0)), (errors, ds, ts, hs))
    return m, ls


def trajectories(dynamics, controller, x0s, duration: float, dt: float, errors=None, disturbances=None):
    """Closed-loop states (B, K + 1, n) at t_0 .. t_K from starts x0s (B, n) over the K
    pieces of ``duration`` at dt, with perfect estimation or the error signals ``errors``
    (B, K, n) (and ``disturbances`` (B, K, k)); the loop of ``simulate``. Batched, compiled."""
    x0s = jnp.asarray(x0s, jnp.float32)
    if x0s.ndim != 2:
        raise ValueError(f"x0s must be (B, n), got {x0s.shape}")
    if duration <= 0 or dt <= 0:
        raise ValueError(f"duration and dt must be > 0, got {duration} and {dt}")
    sched, ts, hs = _pieces(duration, dt)
    K = sched.K
    B, n = x0s.shape
    kd = _kd(dynamics)
    if errors is None:
        errors = jnp.zeros((B, K, n), jnp.float32)
    errors = jnp.asarray(errors, jnp.float32)
    if errors.shape != (B, K, n):
        raise ValueError(f"errors must be (B, K, n) = {(B, K, n)}, got {errors.shape}")
    if disturbances is None:
        disturbances = jnp.broadcast_to(jnp.clip(jnp.zeros(kd), dynamics.d_lo, dynamics.d_hi), (B, K, kd)) \
            if kd else jnp.zeros((B, K, 0), jnp.float32)
    disturbances = jnp.asarray(disturbances, jnp.float32)
    if disturbances.shape != (B, K, kd):
        raise ValueError(f"disturbances must be (B, K, k) = {(B, K, kd)}, got {disturbances.shape}")

    def rollouts(ctrl, x0s, errors, ds):
        pi = _control(dynamics, ctrl)

        def one(x0, es, dd):
            def body(x, inp):
                e, d, t, h = inp
                x = loop_step(dynamics, pi, x, t, h, e, d if kd else None)
                return x, x

            return jnp.concatenate([x0[None], jax.lax.scan(body, x0, (es, dd, ts, hs))[1]], 0)

        return jax.vmap(one)(x0s, errors, ds)

    leaves, treedef = jax.tree_util.tree_flatten(controller)
    settings = (K, float(dt), float(duration))
    if len(leaves) == 1 and leaves[0] is controller:  # not a pytree (a table): a constant of the program
        run = program("trajectories", (dynamics, controller), settings,
                      lambda: jax.jit(lambda x, e, d: rollouts(controller, x, e, d)))
        return np.asarray(run(x0s, errors, disturbances))
    # a pytree controller (an MLP) is an argument: new weights (DAgger's rounds) reuse the program
    run = program("trajectories", (dynamics,), settings + (treedef,), lambda: jax.jit(rollouts))
    return np.asarray(run(controller, x0s, errors, disturbances))


# ------------------------------------------------------------------------------ the replay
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


_DENSE = {}  # (id of the bound, horizon, dt, samples) -> (bound, (K, n)): replays of one run share it


def _dense_bound(error, sched, n: int, samples: int) -> np.ndarray:
    """min over ``samples`` instants of each piece (its ends included) of ebar(t): (K, n),
    each instant through ``errors.error_bound`` (the arithmetic of ``errors.error_inf``)."""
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
    kd = _kd(dynamics)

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


def replay(dynamics, controller, error, failure, states, errors, *, dt: float, horizon: float, disturbances=None,
           margin: float = REPLAY_MARGIN, substeps: int = 16, admissibility_samples: int = 17,
           batch: int = 1024) -> Replay:
    """Confirm witnesses independently of the falsifiers' loop.

    ``states`` (B, n), ``errors`` (B, K, n) and ``disturbances`` (B, K, k) (where the
    dynamics has Gd; None: d = 0 clipped into its box) are re-integrated with float64 RK4,
    ``substeps`` (>= 2, even) steps per piece of the K pieces of ``horizon`` at ``dt``, and
    with half as many, e_k and d_k held, u = clip(pi(x + e_k)) at every stage. The
    difference of the two resolutions' minima of l (at their common instants) is the error
    estimate added to ``margin`` (l's units). Each piece's error is checked against
    ebar(t) at ``admissibility_samples`` instants of the piece (its ends included).
    """
    states = np.asarray(states, np.float64)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    B, n = states.shape
    sched = piece_schedule(horizon, dt)
    K = sched.K
    errors = np.asarray(errors, np.float64)
    if errors.shape != (B, K, n):
        raise ValueError(f"errors must be (B, K, n) = {(B, K, n)} for {horizon} s at dt = {dt} s, got {errors.shape}")
    kd = _kd(dynamics)
    if kd:
        lo, hi = np.asarray(dynamics.d_lo, np.float64), np.asarray(dynamics.d_hi, np.float64)
        if disturbances is None or np.size(disturbances) == 0:
            disturbances = np.broadcast_to(np.clip(0.0, lo, hi), (B, K, kd))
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
                full = _padded(ids, min(batch, 1 << max(3, (len(ids) - 1).bit_length())))
                args = (jnp.asarray(states[full]), jnp.asarray(errors[full]), jnp.asarray(disturbances[full]))
                mf, mf2 = (np.asarray(a, np.float64)[:len(ids)] for a in fine(*args))
                mc, _ = (np.asarray(a, np.float64)[:len(ids)] for a in coarse(*args))
                fine_m[ids], est[ids] = mf, np.abs(mf2 - mc)
    confirmed = admissible & np.isfinite(fine_m) & np.isfinite(est) & (fine_m + est <= -margin)
    return Replay(fine_m, est, admissible, confirmed, float(margin), int(substeps))


def _confirm(dynamics, controller, error, failure, states, min_l, signals, *, dt, horizon, margin, idx=None):
    """Replay the candidates (min_l <= 0) among ``idx`` (default all): (confirmed (B,),
    replay_min_l (B,)) updated in place of fresh arrays. ``signals(ids)`` gives their
    (errors (b, K, n), disturbances (b, K, k) or None)."""
    B = len(min_l)
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    _confirm_into(confirmed, rml, dynamics, controller, error, failure, states, min_l, signals, dt=dt,
                  horizon=horizon, margin=margin, idx=idx)
    return confirmed, rml


def _confirm_into(confirmed, rml, dynamics, controller, error, failure, states, min_l, signals, *, dt, horizon,
                  margin, idx=None, chunk: int = 4096):
    idx = np.arange(len(min_l)) if idx is None else np.asarray(idx)
    cand = idx[np.asarray(min_l)[idx] <= 0]
    for c in range(0, len(cand), chunk):
        ids = cand[c:c + chunk]
        e, d = signals(ids)
        r = replay(dynamics, controller, error, failure, np.asarray(states)[ids], e, dt=dt, horizon=horizon,
                   disturbances=d, margin=margin)
        confirmed[ids], rml[ids] = r.confirmed, r.min_l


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


def _check_margin(margin):
    if not (np.isfinite(margin) and margin >= 0):
        raise ValueError(f"replay_margin must be finite and >= 0, got {margin}")
    return float(margin)


def monte_carlo(dynamics, controller, error, failure, states, horizon: float, *, samples: int = 1000,
                dt: float = 0.01, seed: int = 0, batch: int = 32768, index_offset: int = 0,
                stop_when_falsified: bool = True, backend: str = "auto", speed_bound: bool = True,
                replay_margin: float = REPLAY_MARGIN, progress: bool = True) -> Falsification:
    """Uniform random errors (and disturbances) on every piece; snapshots of the running
    minimum at 10^k samples, each snapshot's candidates replayed (``replay``).

    ``stop_when_falsified``: a state whose witness is confirmed at a snapshot gets no more
    samples (it is proven unsafe; the confirmed sets at every snapshot are unchanged, only
    its min_l is then the minimum up to that snapshot).

    The error e_k of (state i, sample j) is a hash of (seed, index_offset + i, j, k) times
    the piece's admissible bound (``dynamics.admissible_bounds``), d_k (where the dynamics
    has Gd) another hash of the same counter mapped onto [d_lo, d_hi]; so a batch of states
    starting at ``index_offset`` gets exactly what the whole set would (batches on Dask
    agree with one serial run), and ``errors`` (B, K, n), ``disturbances`` (B, K, k), the
    signals of each state's best sample, reproduce its ``min_l`` through ``simulate``.
    Memory is O(states): the minimum runs over samples instead of keeping every sample's
    result (the signals are kept when B K n <= 5e7).

    ``backend``: "jax" (the compiled JAX rollout, any problem, any device); "numba" (the CPU
    kernel of ``cpu_rollouts``: a table controller on the Dubins car among
    ``failure_sets.Discs``; an error for other problems); "auto" (default): numba where it
    applies, is installed and JAX runs on the CPU, else jax. With numba, each state's chosen
    sample (its lowest l in the kernel's float64 rollouts) is replayed through ``simulate``
    at every snapshot and min_l is that (the float32 loop all falsifiers share), and
    ``speed_bound`` stops rollouts that can no longer reach a disc (see ``cpu_rollouts``).
    A bound that is not finite and >= 0 on every piece is refused.
    """
    states = jnp.asarray(states, jnp.float32)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    B, n = states.shape
    if samples < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    replay_margin = _check_margin(replay_margin)
    sched, ts, hs = _pieces(horizon, dt)
    K = sched.K
    kernel = _mc_backend(backend, dynamics, controller, failure, dt)
    ebar = jnp.asarray(admissible_bounds(error, sched, n))
    if not bool(jnp.all(jnp.isfinite(ebar))):
        raise ValueError("the error bound is not finite on some piece of the horizon; fix the bound")
    pi = _control(dynamics, controller)
    kd = _kd(dynamics)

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
    signals_run = program("monte_carlo_signals", (dynamics,), settings, lambda: jax.jit(jax.vmap(signal)))

    def signals_of(ids, js):
        e, d = signals_run(jnp.asarray(ids + index_offset), jnp.asarray(js))
        return np.asarray(e), (np.asarray(d) if kd else None)

    if kernel:
        from .cases.rover import mc_kernel as cpu_rollouts

        ebar64 = np.asarray(ebar, np.float64)
        _simulate_signal = lambda x0, e, d: simulate(dynamics, controller, failure, x0, e, dt, d if kd else None,
                                                     horizon=horizon)[0]
        # one float when every piece is dt long, else the (K,) lengths (the last piece shorter)
        lengths = float(dt) if np.allclose(sched.lengths, dt, rtol=1e-9, atol=0) else np.asarray(sched.lengths)
        states_np = np.asarray(states)
        run = lambda x, sid, j: cpu_rollouts.minima(dynamics, controller, failure, x, sid, j, seed, ebar64, lengths,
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
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    replayed = np.full(B, -1, np.int64)  # the sample whose witness was replayed (-1: none)
    snaps, snap_conf = {}, {}
    bar = _bar(samples, progress, "Monte Carlo (samples)")
    j0 = 0
    for mark in marks:
        # between snapshots the set of states is fixed; a state confirmed falsified by a snapshot
        # gets no more samples when stop_when_falsified (the decision depends on its own samples
        # only, so batches of states still agree with one call)
        active = np.flatnonzero(~confirmed) if stop_when_falsified else np.arange(B)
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
            reported[active] = resimulate(active, best[active])
        # the candidates whose best sample is new since the last replay: confirm them
        todo = active[(reported[active] <= 0) & (replayed[active] != best[active])]
        confirmed[todo], rml[todo] = False, np.nan
        _confirm_into(confirmed, rml, dynamics, controller, error, failure, np.asarray(states), reported,
                      lambda ids: signals_of(ids, best[ids]), dt=dt, horizon=horizon, margin=replay_margin, idx=todo)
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
    method = "monte carlo" + (f" (numba CPU kernel{', speed-bound stop' if speed_bound else ''}; "
                              "chosen samples replayed through simulate)" if kernel else " (jax)")
    return Falsification(np.asarray(states), reported, errs, method, snaps, dt, disturbances=dists,
                         confirmed=confirmed, replay_min_l=rml, replay_margin=replay_margin,
                         snapshot_confirmed=snap_conf)


def _mc_backend(backend, dynamics, controller, failure, dt) -> bool:
    """True when monte_carlo runs on the numba kernel (see its ``backend``)."""
    from .cases.rover import mc_kernel as cpu_rollouts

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
                stop_when_falsified: bool = True, init_errors=None, init_disturbances=None,
                replay_margin: float = REPLAY_MARGIN, progress: bool = True) -> Falsification:
    """Projected gradient on a soft minimum of l along the rollout, multi-start, over the
    error signal and (where the dynamics has Gd) the disturbance signal.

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
    """
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    replay_margin = _check_margin(replay_margin)
    sched = piece_schedule(horizon, dt)
    K = sched.K
    ebar = jnp.asarray(admissible_bounds(error, sched, n))
    safe_ebar = jnp.where(ebar > 0, ebar, 1.0)
    kd = _kd(dynamics)
    if kd:
        d_lo, d_hi = jnp.asarray(dynamics.d_lo, jnp.float32), jnp.asarray(dynamics.d_hi, jnp.float32)
    else:
        d_lo = d_hi = jnp.zeros((0,), jnp.float32)
    d_mid, d_half = 0.5 * (d_lo + d_hi), 0.5 * (d_hi - d_lo)
    sim = lambda x0, e, d: simulate(dynamics, controller, failure, x0, e, dt, d if kd else None, horizon=horizon)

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
        return ms[b], es[b], ds[b]

    # one compiled program per problem and settings: in_batches units and repeated calls reuse it
    settings = (K, float(dt), float(horizon), int(iterations), float(step_size), float(temperature),
                np.asarray(ebar).tobytes())
    problem = (dynamics, controller, failure)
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
    conf = lambda ids: _confirm_into(confirmed, rml, dynamics, controller, error, failure, np.asarray(states), best_l,
                                     lambda i: (best_e[i], best_d[i] if kd else None), dt=dt, horizon=horizon,
                                     margin=replay_margin, idx=ids)
    if init_errors is not None:
        init_errors = np.asarray(init_errors, np.float32)
        if init_errors.shape != (B, K, n):
            raise ValueError(f"init_errors must be (B, K, n) = {(B, K, n)}, got {init_errors.shape}")
        if not np.all(np.isfinite(init_errors)):
            raise ValueError("init_errors contain non-finite values")
        init_errors = np.clip(init_errors, -np.asarray(ebar), np.asarray(ebar))
        if init_disturbances is None or not kd:
            init_d = best_d.copy()
        else:
            init_d = np.asarray(init_disturbances, np.float32)
            if init_d.shape != (B, K, kd) or not np.all(np.isfinite(init_d)):
                raise ValueError(f"init_disturbances must be finite, (B, K, k) = {(B, K, kd)}, got {init_d.shape}")
            init_d = np.clip(init_d, np.asarray(d_lo), np.asarray(d_hi))
        if stop_when_falsified:
            # a seed that already gives a confirmed witness is one as it is: no search from it
            hard = program("adversarial_seeds", problem, settings[:3], lambda: jax.jit(jax.vmap(
                lambda x0, e, d: sim(x0, e, d)[0])))
            for c in range(0, B, batch):
                ids = np.arange(c, min(c + batch, B))
                full = _padded(ids, batch)
                m = np.asarray(hard(states[full], jnp.asarray(init_errors[full]), jnp.asarray(init_d[full])))[:len(ids)]
                hit = ids[m <= 0]
                best_l[hit], best_e[hit], best_d[hit] = m[m <= 0], init_errors[hit], init_d[hit]
            conf(np.flatnonzero(best_l <= 0))
            # an unconfirmed seed is searched like any start
            best_l[(best_l <= 0) & ~confirmed] = np.inf
    elif init_disturbances is not None:
        raise ValueError("init_disturbances need init_errors")
    first = -1 if init_errors is not None else 0
    bar = _bar((starts - first) * B, progress, "adversarial search (state-starts)")
    for s in range(first, starts):
        # a state confirmed falsified by an earlier start (or by its seed) is proven unsafe: no more starts for it
        active = np.flatnonzero(~confirmed) if stop_when_falsified else np.arange(B)
        bar.update(B - len(active))
        changed = []
        for c in range(0, len(active), batch):
            idx = active[c:c + batch]
            ids = _padded(idx, batch)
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
    return Falsification(np.asarray(states), best_l, best_e, "adversarial (projected gradient)", {}, dt,
                         disturbances=best_d if kd else np.empty((0,)), confirmed=confirmed, replay_min_l=rml,
                         replay_margin=replay_margin)


def value_guided(dynamics, controller, error, failure, states, verification, horizon: float | None = None, *,
                 dt: float = 0.01, batch: int = 2048, search: bool | None = None, keep_errors: bool = False,
                 replay_margin: float = REPLAY_MARGIN, progress: bool = True) -> Falsification:
    """Roll out the value function's worst-case policy from each state (batched).

    On piece k (forward time t_k) the error is the corner of the piece's admissible box
    (plus, for non-monotone controllers, a short projected-gradient search; for a table,
    the exact extremes) minimising grad V . G u, and d = ``rollout.worst_disturbance``,
    with V at time to go ``horizon - t_k``; both held over the piece. ``horizon`` may be
    shorter than the verification's only for a time-invariant error bound and dynamics
    (then V at a time to go does not depend on the horizon it came from). The signals
    (B, K, n) and (B, K, k) are kept only with ``keep_errors`` (they would not fit for whole
    BRTs; e.g. to seed ``adversarial(init_errors=)``); candidates are replayed batch by
    batch either way. ``rollout(..., policy="worst")`` from a state reproduces its trajectory.
    """
    from .controllers.tabulated import TabulatedController
    from .rollout import _make_scan, saved_slice_indices

    err = as_error(error)
    T = float(verification.horizon if horizon is None else horizon)
    if T > verification.horizon + 1e-9:
        raise ValueError(f"horizon {T} s is longer than the verification's ({verification.horizon} s)")
    if abs(T - verification.horizon) > 1e-9 and not err.time_invariant:
        raise ValueError("a horizon other than the verification's needs a time-invariant error bound")
    if not callable(failure):
        raise ValueError("value_guided needs the failure function l(x) as a callable")
    replay_margin = _check_margin(replay_margin)
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    if abs(T - verification.horizon) > 1e-9 and not dynamics.time_invariant(n):
        raise ValueError("a horizon other than the verification's needs time-invariant dynamics (the rollout "
                         "starts at forward time 0, V's time to go would not match)")
    sched, ts, hs = _pieces(T, dt)
    K = sched.K
    kd = _kd(dynamics)
    vf = verification.value
    grads = vf.gradients
    idx = jnp.asarray(saved_slice_indices(vf.times, sched.starts, T), jnp.int32)
    ebar = jnp.asarray(admissible_bounds(err, sched, n))
    keys = jax.random.split(jax.random.PRNGKey(0), K)
    if search is None:
        search = not getattr(controller, "monotone", False)

    # for a table the scan searches the box exactly (boxes up to the largest of the horizon)
    scan = _make_scan(dynamics, controller, failure, "worst", vf.grid, n, search,
                      ebar_max=np.asarray(ebar).max(0))

    def one(x0, grads):  # grads an argument: a closure constant would be embedded in the program
        xs, xh, us, es, ds, ls = scan(x0, ebar, ts, hs, idx, keys, grads)
        # fmin: a rollout that leaves the controller's domain (NaN) keeps an earlier collision
        return jnp.fmin(failure(x0), jnp.nanmin(ls)), es, ds

    run = jax.jit(jax.vmap(one, in_axes=(0, None)))
    min_l = np.empty(B, np.float32)
    errs = np.zeros((B, K, n) if keep_errors else (0,), np.float32)
    dists = np.zeros((B, K, kd) if keep_errors and kd else (0,), np.float32)
    confirmed, rml = np.zeros(B, bool), np.full(B, np.nan)
    chunks = range(0, B, batch)
    bar = _bar(len(chunks), progress, "value-guided falsifier")
    for c in chunks:
        ids = np.arange(c, min(c + batch, B))
        full = _padded(ids, batch)
        m, e, d = run(states[full], grads)
        m, e, d = np.asarray(m)[:len(ids)], np.asarray(e)[:len(ids)], np.asarray(d)[:len(ids)]
        min_l[ids] = m
        # this batch's candidates replayed now: their signals are not kept for the whole set
        cf, rm = _confirm(dynamics, controller, err, failure, np.asarray(states)[ids], m,
                          lambda i: (e[i], d[i] if kd else None), dt=dt, horizon=T, margin=replay_margin)
        confirmed[ids], rml[ids] = cf, rm
        if keep_errors:
            errs[ids] = e
            if kd:
                dists[ids] = d
        bar.update(1)
    bar.close()
    how = "exact table extremes over the box" if isinstance(controller, TabulatedController) else \
        "corners" + (" + gradient search" if search else "")
    return Falsification(np.asarray(states), min_l, errs, f"value-guided worst case ({how})", {}, dt,
                         disturbances=dists, confirmed=confirmed, replay_min_l=rml, replay_margin=replay_margin)


def _batch_unit(method, offset, states, dynamics, controller, error, failure, horizon, options, init_errors=None,
                init_disturbances=None):
    """One unit of ``in_batches``: a falsifier on a batch of states (global offset)."""
    fn = {"monte_carlo": monte_carlo, "adversarial": adversarial}[method]
    if init_errors is not None:
        options = {**options, "init_errors": init_errors}
    if init_disturbances is not None:
        options = {**options, "init_disturbances": init_disturbances}
    r = fn(dynamics, controller, error, failure, np.asarray(states, np.float32), horizon, index_offset=offset,
           progress=False, **options)
    return {"min_l": r.min_l, "errors": r.errors, "disturbances": r.disturbances, "method": np.asarray(r.method),
            "confirmed": r.confirmed, "replay_min_l": r.replay_min_l, "replay_margin": np.asarray(r.replay_margin),
            **{f"snap_{k}": v for k, v in r.snapshots.items()},
            **{f"snapconf_{k}": v for k, v in r.snapshot_confirmed.items()}}


def in_batches(method: str, dynamics, controller, error, failure, states, horizon: float, *,
               states_per_unit: int = 2048, scheduler: str = "auto", run_dir: str | None = None, key: str = "",
               resume: bool = False, progress: bool = True, **options) -> Falsification:
    """``monte_carlo`` or ``adversarial`` over batches of states as units of
    ``rovercore.parallel.run_units`` (in-process, a local Dask cluster or a remote one).

    The result equals one serial call on all states (the random signals are keyed by
    the global state index), replays and confirmations included. ``options`` go to the
    falsifier (samples, dt, seed, replay_margin, ...). Unit files go to
    ``<run_dir>/units/<method>-NNNNN.npz`` when run_dir is given; unit files without the
    replay's fields (written before it existed) are refused.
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
    # per-state seeds are split with the states; None (not given) is dropped
    per_state = {k: v for k in ("init_errors", "init_disturbances") if (v := options.pop(k, None)) is not None}
    units = [parallel.Unit(f"{method}-{i:05d}", {"offset": int(c), "states": states[c:c + states_per_unit],
                                                 **{k: np.asarray(v[c:c + states_per_unit])
                                                    for k, v in per_state.items()}})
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
    if any("confirmed" not in p for p in parts):
        raise ValueError("unit files without the replay's confirmation (written by an older rovercore): "
                         "use a new key or run_dir")
    min_l = np.concatenate([p["min_l"] for p in parts])

    def joined(name):
        arrs = [p[name] for p in parts]
        return np.concatenate(arrs) if all(a.ndim == 3 for a in arrs) else np.empty((0,))

    snaps = {int(k[5:]): np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("snap_")}
    snapc = {int(k[9:]): np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("snapconf_")}
    labels = sorted({str(p["method"]) for p in parts})
    return Falsification(states, min_l, joined("errors"), " / ".join(labels), dict(sorted(snaps.items())),
                         float(options.get("dt", 0.01)), disturbances=joined("disturbances"),
                         confirmed=np.concatenate([p["confirmed"] for p in parts]),
                         replay_min_l=np.concatenate([p["replay_min_l"] for p in parts]),
                         replay_margin=float(max(float(p["replay_margin"]) for p in parts)),
                         snapshot_confirmed=dict(sorted(snapc.items())))


def soundness_report(verification, falsified: Falsification, *, t: float = 0.0, margin: float | None = None) -> dict:
    """Compare a BRT with a falsifier on the same states.

    ``falsified_outside_brt``: states with a confirmed witness (``Falsification.falsified``:
    the replay confirmed it) whose V exceeds ``margin`` (must be 0: the BRT is sound up to
    the grid's numerical error); ``brt_not_falsified``: BRT states no confirmed witness was
    found for (what is unknown); ``candidates_not_confirmed``: min l <= 0 in the falsifier's
    loop but not confirmed by the replay (counted nowhere else). The default margin is
    local: one cell diagonal times |grad V| at each state (V's node gradient at time ``t``
    interpolated there: the value change across one cell, the order of the grid's numerical
    error); its largest value is reported.
    """
    from .value import node_gradient

    v = np.asarray(verification.at(falsified.states, t, out_of_bounds="nan"))
    rule = "given" if margin is not None else "one cell diagonal x |grad V| at the state"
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
        "candidates_not_confirmed": int((falsified.candidates & ~falsified.confirmed).sum()),
        "in_brt": int(in_brt.sum()),
        "falsified_outside_brt": int((fals & (v > margin)).sum()),
        # states off the value function's grid (V is NaN there): neither inside nor outside
        "falsified_off_grid": int((fals & ~np.isfinite(v)).sum()),
        "falsified_outside_brt_without_margin": int((fals & ~in_brt).sum()),
        "brt_not_falsified": int((in_brt & ~fals).sum()),
        "margin": float(np.max(margin)) if margin.size else 0.0,
        "margin_rule": rule,
        "replay_margin": float(falsified.replay_margin),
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
