"""Falsifiers: search for error signals that drive the closed loop into failure.

They give the other side of the answer: a state falsified here is proven unsafe (a
concrete trajectory enters {l <= 0}), so the true BRT contains it; the BRT of
verify() must then contain it too (soundness). Both are vectorised over states and
samples in JAX and use RK4 with the error held over each step (dt, default 0.01 s).

* ``monte_carlo``: N rollouts per state with e drawn uniformly in the box at every
  step (the paper's baseline); running minima are reported at N = 10, 100, 1000, ...
* ``adversarial``: projected-gradient descent on a soft minimum of l along the
  rollout over the whole error signal, from several random starts; stronger than
  sampling.

Both return the lowest l found per state and the error signal that achieved it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import jax
import jax.numpy as jnp
import numpy as np

from .errors import as_error

__all__ = ["Falsification", "monte_carlo", "adversarial", "soundness_report", "simulate"]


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


def _closed_loop_step(dynamics, controller):
    u_lo, u_hi = jnp.asarray(dynamics.u_lo), jnp.asarray(dynamics.u_hi)
    args = dynamics._args()

    def f(x, u):
        return dynamics.f0(x, 0.0, *args) + dynamics.G(x, 0.0, *args) @ u

    def step(x, e, dt):
        u = jnp.clip(controller.one(x + e), u_lo, u_hi)
        k1 = f(x, u)
        k2 = f(x + 0.5 * dt * k1, u)
        k3 = f(x + 0.5 * dt * k2, u)
        k4 = f(x + dt * k3, u)
        return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    return step


def simulate(dynamics, controller, failure, x0, errors, dt: float):
    """min over the rollout of l, for one state x0 (n,) and an error signal (K, n). Traceable."""
    step = _closed_loop_step(dynamics, controller)

    def body(carry, e):
        x, m = carry
        x = step(x, e, dt)
        return (x, jnp.minimum(m, failure(x))), failure(x)

    (_, m), ls = jax.lax.scan(body, (x0, failure(x0)), errors)
    return m, ls


def _ebar_schedule(error, K, dt, n):
    err = as_error(error)
    return jnp.stack([jnp.asarray(err(k * dt), jnp.float32) for k in range(K)]) if not err.time_invariant \
        else jnp.broadcast_to(jnp.asarray(err(0.0), jnp.float32), (K, n))


def monte_carlo(dynamics, controller, error, failure, states, horizon: float, *, samples: int = 1000,
                dt: float = 0.01, seed: int = 0, batch: int = 4096, progress: bool = True) -> Falsification:
    """Uniform random errors at every step; snapshots of the running minimum at 10^k samples."""
    states = jnp.asarray(states, jnp.float32)
    B, n = states.shape
    K = int(round(horizon / dt))
    if K <= 0 or samples < 1:
        raise ValueError(f"need horizon >= dt ({dt} s) and samples >= 1, got {horizon}, {samples}")
    ebar = _ebar_schedule(error, K, dt, n)
    key = jax.random.PRNGKey(seed)

    @jax.jit
    def run(xs, sample_ids, state_ids):
        def one(x0, sid, j):
            k = jax.random.fold_in(jax.random.fold_in(key, sid), j)
            e = jax.random.uniform(k, (K, n), minval=-1.0, maxval=1.0) * ebar
            return simulate(dynamics, controller, failure, x0, e, dt)[0]

        return jax.vmap(one)(xs, state_ids, sample_ids)

    per_sample = np.empty((B, samples), np.float32)
    total = B * samples  # pair p is (state p % B, sample p // B): sample-major
    chunks = range(0, total, batch)
    bar = _bar(len(chunks), progress, "Monte Carlo")
    for c in chunks:
        p = np.arange(c, min(c + batch, total))
        blk = np.stack([p % B, p // B], -1)
        pad = batch - len(blk)
        ids = np.concatenate([blk, np.repeat(blk[-1:], pad, 0)]) if pad else blk
        out = np.asarray(run(states[ids[:, 0]], jnp.asarray(ids[:, 1]), jnp.asarray(ids[:, 0])))
        per_sample[blk[:, 0], blk[:, 1]] = out[:len(blk)]
        bar.update(1)
    bar.close()
    best = per_sample.argmin(1)
    min_l = per_sample.min(1)
    snaps = {}
    N = 10
    while N < samples:
        snaps[N] = per_sample[:, :N].min(1)
        N *= 10
    snaps[samples] = min_l
    errs = np.stack([np.asarray(jax.random.uniform(
        jax.random.fold_in(jax.random.fold_in(key, int(b)), int(best[b])), (K, n), minval=-1.0, maxval=1.0)
        * ebar) for b in range(B)]) if B * K * n <= 5e7 else np.empty((0,))
    return Falsification(np.asarray(states), min_l, errs, "monte carlo", snaps, dt)


def adversarial(dynamics, controller, error, failure, states, horizon: float, *, starts: int = 4,
                iterations: int = 100, dt: float = 0.01, seed: int = 0, temperature: float = 0.05,
                step_size: float = 0.2, batch: int = 256, progress: bool = True) -> Falsification:
    """Projected gradient on a soft minimum of l along the rollout, multi-start.

    The error signal is parametrised per step, e_k in [-ebar_k, ebar_k] (projection by
    clipping); the update is a normalised (sign) gradient step of ``step_size`` times
    the box half-width. The reported min l is the hard minimum of the final signal.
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
        # also try the bang-bang signal of the final iterate (errors at the box faces)
        e_bang = jnp.sign(e / safe_ebar) * ebar
        m1 = simulate(dynamics, controller, failure, x0, e, dt)[0]
        m2 = simulate(dynamics, controller, failure, x0, e_bang, dt)[0]
        return jnp.where(m2 < m1, m2, m1), jnp.where(m2 < m1, e_bang, e)

    run = jax.jit(jax.vmap(optimise))
    key = jax.random.PRNGKey(seed)
    best_l = np.full(B, np.inf, np.float32)
    best_e = np.zeros((B, K, n), np.float32)
    chunks = [(s, c) for s in range(starts) for c in range(0, B, batch)]
    bar = _bar(len(chunks), progress, "adversarial search")
    for s, c in chunks:
        idx = np.arange(c, min(c + batch, B))
        pad = batch - len(idx)
        ids = np.concatenate([idx, np.repeat(idx[-1:], pad)]) if pad else idx
        k = jax.random.fold_in(key, s)
        e0 = jax.random.uniform(k, (len(ids), K, n), minval=-1.0, maxval=1.0) * ebar if s else \
            jnp.zeros((len(ids), K, n))
        m, e = run(states[ids], e0)
        m, e = np.asarray(m)[:len(idx)], np.asarray(e)[:len(idx)]
        better = m < best_l[idx]
        best_l[idx[better]] = m[better]
        best_e[idx[better]] = e[better]
        bar.update(1)
    bar.close()
    return Falsification(np.asarray(states), best_l, best_e, "adversarial (projected gradient)", {}, dt)


def soundness_report(verification, falsified: Falsification, *, t: float = 0.0, margin: float | None = None) -> dict:
    """Compare a BRT with a falsifier on the same states.

    ``falsified_outside_brt``: states with a real failing trajectory whose V exceeds
    ``margin`` (must be 0: the BRT is sound up to the grid's numerical error);
    ``brt_not_falsified``: BRT states no trajectory was found for (what is unknown).
    The default margin is local: one cell diagonal times |grad V| at each state (the
    value change across one cell, the order of the grid's numerical error); its
    largest value is reported.
    """
    from .rollout import value_gradient

    v = np.asarray(verification.at(falsified.states, t, out_of_bounds="nan"))
    if margin is None:
        vf = verification.value
        slice_ = np.asarray(vf._slice(t - verification.horizon))
        g = np.asarray(vf.grid.interpolate(value_gradient(vf.grid, slice_), falsified.states, out_of_bounds="nan"))
        margin = math.hypot(*vf.grid.spacing) * np.linalg.norm(g, axis=-1)
    margin = np.broadcast_to(np.asarray(margin, float), v.shape)
    fals = falsified.falsified
    in_brt = v <= 0
    return {
        "states": int(len(v)),
        "falsified": int(fals.sum()),
        "in_brt": int(in_brt.sum()),
        "falsified_outside_brt": int((fals & (v > margin)).sum()),
        "falsified_outside_brt_without_margin": int((fals & ~in_brt).sum()),
        "brt_not_falsified": int((in_brt & ~fals).sum()),
        "margin": float(np.nanmax(margin)) if margin.size else 0.0,
        "margin_rule": "one cell diagonal x |grad V| at the state" if margin.ndim and margin.size > 1
        and not np.all(margin == margin.flat[0]) else "given",
        "method": falsified.method,
    }


class _NoBar:
    def update(self, k):
        pass

    def close(self):
        pass


def _bar(total, enabled, desc):
    if not enabled:
        return _NoBar()
    from tqdm.auto import tqdm

    return tqdm(total=total, desc=desc, delay=2.0, leave=False)
