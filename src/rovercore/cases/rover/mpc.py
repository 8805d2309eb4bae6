"""A batched, deterministic MPC expert for the Dubins rover (paper section 6.2), in JAX.

For each state x0 it minimises over the control sequence u_0..u_{K-1} in [-w, w]

    J = sum_{k=1..K} c(x_k) + rate * sum_{k=1..K-1} (u_k - u_{k-1})^2,
    c(x) = (p_x - gx)^2 + (p_y - gy)^2 + weight * sum_i softplus_beta(margin - sd_i(x)),

with Euler steps x_{k+1} = x_k + dt f(x_k, u_k) of the Dubins car (v constant) and
sd_i the signed distance to obstacle i. Each state keeps only its ``nearest_obstacles``
nearest obstacles (by sd at x0): the rollout moves at most K dt v from x0, so the
dropped terms are bounded by ``truncation_bound(x0)``; ``table()`` computes that bound
for every state and refuses a table where it exceeds 1e-9 (the rover's 7 obstacles
with 4 kept: far under float32 resolution everywhere). This is most of the
speed: the obstacle terms dominate the cost. The solver is projected Adam on the
sequence from several fixed starts (constant -w, 0, w), keeping the best
final cost: every state is solved on its own with the same fixed iterations, so the
table does not depend on the order or the batching of the states (a solver warm-started
from the previous grid point would make the table order-dependent).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ... import _util

__all__ = ["RoverMPC"]


@dataclass(frozen=True)
class RoverMPC:
    """The rover's MPC expert (units m, rad, s)."""

    obstacles: tuple = ((3.0, 2.0, 1.0), (6.0, -1.0, 0.3), (9.0, 0.8, 0.5), (12.0, -1.5, 0.7), (14.0, 1.0, 0.4),
                        (17.0, -0.5, 0.6), (18.5, 1.5, 0.4))  # (x, y, radius)
    goal: tuple = (20.0, 0.0)
    v: float = 1.0
    w_max: float = 1.0
    steps: int = 5
    dt: float = 0.1
    margin: float = 0.5 + float(np.hypot(0.05, 0.05))
    weight: float = 20.0
    beta: float = 10.0
    rate: float = 0.01
    iterations: int = 40
    learning_rate: float = 0.15
    starts: tuple = (-1.0, 0.0, 1.0)  # fractions of w_max
    nearest_obstacles: int = 4  # obstacles kept per state (the rest are provably negligible; see truncation_bound)

    def _kept(self) -> int:
        return max(1, min(int(self.nearest_obstacles), len(self.obstacles)))

    def _signed_distances(self, x0):
        obs = jnp.asarray(self.obstacles, jnp.float32)
        return jnp.hypot(x0[..., 0:1] - obs[:, 0], x0[..., 1:2] - obs[:, 1]) - obs[:, 2]

    def nearest(self, x0):
        """The ``nearest_obstacles`` obstacles (K, 3) of one state, nearest first (stable order)."""
        order = jnp.argsort(self._signed_distances(x0), stable=True)
        return jnp.asarray(self.obstacles, jnp.float32)[order[: self._kept()]]

    def truncation_bound(self, x0):
        """Upper bound (...,) on what the dropped obstacles add to J for states x0 (..., 3).

        Every Euler step moves v dt, so sd_i(x_k) >= sd_i(x0) - K v dt, and softplus is
        increasing: each dropped term is at most weight * softplus(margin - sd_i(x0) + K v dt)
        per stage, over K stages.
        """
        sd = jnp.sort(self._signed_distances(jnp.asarray(x0, jnp.float32)), axis=-1)[..., self._kept():]
        reach = self.steps * self.v * self.dt
        soft = jnp.logaddexp(0.0, self.beta * (self.margin - sd + reach)) / self.beta
        return self.steps * self.weight * jnp.sum(soft, axis=-1)

    def cost(self, u, x0, obstacles=None):
        """J for one state x0 (3,) and sequence u (K,); all obstacles unless given (k, 3)."""
        obs = jnp.asarray(self.obstacles if obstacles is None else obstacles, jnp.float32)

        def stage(x):
            # sqrt of the squares, not hypot: XLA's overflow-safe hypot is twice as slow here;
            # the 1e-12 keeps the gradient finite at an obstacle's centre (changes sd by < 1e-6 m)
            sd = jnp.sqrt(jnp.square(x[0] - obs[:, 0]) + jnp.square(x[1] - obs[:, 1]) + 1e-12) - obs[:, 2]
            soft = jnp.logaddexp(0.0, self.beta * (self.margin - sd)) / self.beta
            return (x[0] - self.goal[0]) ** 2 + (x[1] - self.goal[1]) ** 2 + self.weight * jnp.sum(soft)

        # unrolled (K is small): one fused program per optimiser step across the batch
        px, py, th = x0[0], x0[1], x0[2]
        total = 0.0
        for k in range(self.steps):
            px = px + self.dt * self.v * jnp.cos(th)
            py = py + self.dt * self.v * jnp.sin(th)
            th = th + self.dt * u[k]
            total = total + stage(jnp.stack([px, py, th]))
        return total + self.rate * jnp.sum(jnp.square(u[1:] - u[:-1]))

    def solve_one(self, x0):
        """(first control, best cost, best sequence) for one state."""
        opt = optax.adam(self.learning_rate)
        near = self.nearest(x0)
        cost = lambda u: self.cost(u, x0, near)
        grad = jax.grad(cost)
        w = self.w_max

        def run(u0):
            def it(carry, _):
                u, s = carry
                g = grad(u)
                upd, s = opt.update(g, s, u)
                u = jnp.clip(optax.apply_updates(u, upd), -w, w)
                return (u, s), None

            (u, _), _ = jax.lax.scan(it, (u0, opt.init(u0)), None, length=self.iterations)
            return u, cost(u)

        u0s = jnp.asarray(self.starts, jnp.float32)[:, None] * w * jnp.ones((1, self.steps), jnp.float32)
        us, cs = jax.vmap(run)(u0s)
        k = jnp.argmin(cs)
        return us[k, 0], cs[k], us[k]

    def table(self, states, batch: int = 8192, progress: bool = True):
        """First controls (N,) and costs (N,) for states (N, 3), in fixed-size batches.

        Raises if dropping the far obstacles could change some state's cost by more
        than 1e-9 (raise ``nearest_obstacles`` then).
        """
        states = np.asarray(states, np.float32)
        if states.ndim != 2 or states.shape[-1] != 3 or not np.all(np.isfinite(states)):
            raise ValueError(f"states must be a finite (N, 3) array, got shape {states.shape}")
        trunc = float(jnp.max(self.truncation_bound(states))) if len(states) else 0.0
        if trunc > 1e-9:
            raise ValueError(f"keeping {self._kept()} nearest obstacles could change the MPC cost by up to "
                             f"{trunc:.2e} at some state: raise RoverMPC.nearest_obstacles (has "
                             f"{len(self.obstacles)} obstacles)")
        f = _batched_solver(self)
        N = len(states)
        u = np.empty(N, np.float32)
        c = np.empty(N, np.float32)
        bar = _util.progress_bar(N, progress, "MPC table")
        for s in range(0, N, batch):
            blk = states[s:s + batch]
            pad = batch - len(blk) if N > batch else 0
            if pad:
                blk = np.concatenate([blk, np.repeat(blk[-1:], pad, 0)])
            uu, cc, _ = f(jnp.asarray(blk))
            u[s:s + batch] = np.asarray(uu)[: len(blk) - pad]
            c[s:s + batch] = np.asarray(cc)[: len(blk) - pad]
            bar.update(len(blk) - pad)
        bar.close()
        return u, c


@functools.lru_cache(maxsize=8)
def _batched_solver(mpc: RoverMPC):
    """One compiled batched solver per MPC configuration (frozen, hashable)."""
    return jax.jit(jax.vmap(mpc.solve_one))
