"""A batched, deterministic MPC expert for the Dubins rover (REFERENCE 2.2), in JAX.

For each state x0 it minimises over the control sequence u_0..u_{K-1} in [-w, w]

    J = sum_{k=1..K} c(x_k) + rate * sum_{k=1..K-1} (u_k - u_{k-1})^2,
    c(x) = (p_x - gx)^2 + (p_y - gy)^2 + weight * sum_i softplus_beta(margin - sd_i(x)),

with Euler steps x_{k+1} = x_k + dt f(x_k, u_k) of the Dubins car (v constant) and
sd_i the signed distance to obstacle i. The solver is projected Adam on the
sequence from several fixed starts (constant -w, 0, w), keeping the best
final cost: every state is solved on its own with the same fixed iterations, so the
table does not depend on the order or the batching of the states (the reference
warm-starts from the previous grid point, which makes its table order-dependent).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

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

    def cost(self, u, x0):
        """J for one state x0 (3,) and sequence u (K,)."""
        obs = jnp.asarray(self.obstacles, jnp.float32)

        def stage(x):
            sd = jnp.hypot(x[0] - obs[:, 0], x[1] - obs[:, 1]) - obs[:, 2]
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
        import optax

        opt = optax.adam(self.learning_rate)
        grad = jax.grad(self.cost)
        w = self.w_max

        def run(u0):
            def it(carry, _):
                u, s = carry
                g = grad(u, x0)
                upd, s = opt.update(g, s, u)
                u = jnp.clip(optax.apply_updates(u, upd), -w, w)
                return (u, s), None

            (u, _), _ = jax.lax.scan(it, (u0, opt.init(u0)), None, length=self.iterations)
            return u, self.cost(u, x0)

        u0s = jnp.asarray(self.starts, jnp.float32)[:, None] * w * jnp.ones((1, self.steps), jnp.float32)
        us, cs = jax.vmap(run)(u0s)
        k = jnp.argmin(cs)
        return us[k, 0], cs[k], us[k]

    def table(self, states, batch: int = 8192, progress: bool = True):
        """First controls (N,) and costs (N,) for states (N, 3), in fixed-size batches."""
        states = np.asarray(states, np.float32)
        f = _batched_solver(self)
        from tqdm.auto import tqdm

        N = len(states)
        u = np.empty(N, np.float32)
        c = np.empty(N, np.float32)
        bar = tqdm(total=N, desc="MPC table", unit="state", delay=2.0, leave=False, disable=not progress)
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
