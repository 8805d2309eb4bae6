"""Monte Carlo falsifier throughput on the rover (MPC table controller, growing error).

rovercore's ``falsify.monte_carlo`` on its two backends: "numba" (the CPU kernel of
``rovercore.cases.rover.mc_kernel``, with and without the speed-bound stop) and "jax" (uniforms from
a counter hash inside the rollout loop, ``dynamics.loop_step``, the table read as one 2^n
block per lookup), against a straightforward JAX peer written here: one threefry key per
rollout, the (K, n) error signal drawn up front, ``Grid.interpolate`` (2^n point gathers).
All simulate the same loop (one RK4 step per piece, the control re-evaluated at every
stage) on the same states, samples, dt = 0.01 s and 5 s horizon in this process; printed:
rollout steps (pieces) per second (of the full 500-piece rollouts, so a stopped rollout
counts all its pieces), the ratios, and what the paper's default (100 x 100 states x 10^4
samples x 500 pieces) would take at each measured rate. The falsifier's times include its
replay of the candidates (``falsify.replay``); the peer has none.

    python benchmarks/monte_carlo.py [--states 1000] [--samples 128] [--quick]

``--quick``: the rover's quick configuration (a coarser MPC table, computed in minutes
where the full one is not cached), for checking that the benchmark runs.
"""

from __future__ import annotations

import argparse
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import rovercore as rc
from rovercore import falsify
from rovercore.cases import rover
from rovercore.dynamics import admissible_bounds, piece_schedule
from rovercore.systems import dubins_car


def peer(dyn, ctrl, ebar, failure, states, samples, dt, K):
    """Threefry + RK4 with the control at every stage, the plain way (the Dubins car is
    time-invariant: the stages' times do not enter)."""
    args = () if dyn.params is None else (dyn.params,)  # how ControlAffineDynamics passes its params
    u_lo, u_hi = jnp.asarray(dyn.u_lo), jnp.asarray(dyn.u_hi)

    def one(x0, key):
        e = jax.random.uniform(key, (K, 3), minval=-1.0, maxval=1.0) * ebar

        def body(c, ek):
            x, m = c
            f = lambda y: dyn.f0(y, 0.0, *args) + dyn.G(y, 0.0, *args) @ jnp.clip(
                ctrl.grid.interpolate(ctrl.table, y + ek, out_of_bounds="nan"), u_lo, u_hi)
            k1 = f(x)
            k2 = f(x + 0.5 * dt * k1)
            k3 = f(x + 0.5 * dt * k2)
            k4 = f(x + dt * k3)
            x = x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
            return (x, jnp.minimum(m, failure(x))), None

        return jax.lax.scan(body, (x0, failure(x0)), e)[0][1]

    run = jax.jit(jax.vmap(one))
    xs = jnp.repeat(jnp.asarray(states), samples, 0)
    keys = jax.random.split(jax.random.PRNGKey(0), len(xs))
    run(xs[:8], keys[:8]).block_until_ready()
    t0 = time.perf_counter()
    m = run(xs, keys).block_until_ready()
    return time.perf_counter() - t0, np.asarray(m).reshape(len(states), samples).min(1)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--states", type=int, default=1000)
    ap.add_argument("--samples", type=int, default=128)
    ap.add_argument("--quick", action="store_true", help="the rover's quick configuration (coarser MPC table)")
    args = ap.parse_args()
    cfg = rover.RoverConfig(progress=False)
    if args.quick:
        cfg = rover.quick(cfg)
    table, _ = rover.mpc_table(cfg)
    dyn = dubins_car()
    err = rc.GrowingBoxError(cfg.error_rate)
    rng = np.random.default_rng(0)
    S, N, dt, T = args.states, args.samples, 0.01, 5.0
    sched = piece_schedule(T, dt)
    K = sched.K  # 500 pieces of dt: the peer's fixed step is the same loop
    states = np.stack([rng.uniform(0, 20, S), rng.uniform(-5, 5, S), np.zeros(S)], -1).astype(np.float32)
    states = states[np.asarray(jax.vmap(rover.failure)(jnp.asarray(states))) > 0]
    S = len(states)
    steps = S * N * K
    runs = {}
    for label, opts in (("numba, speed bound", {"backend": "numba"}),
                        ("numba, every step", {"backend": "numba", "speed_bound": False}),
                        ("jax", {"backend": "jax"})):
        # compile (and warm the replay programs) on the same shapes first
        falsify.monte_carlo(dyn, table, err, rover.failure, states, T, samples=N, progress=False, **opts)
        t0 = time.perf_counter()
        res = falsify.monte_carlo(dyn, table, err, rover.failure, states, T, samples=N, progress=False, **opts)
        runs[label] = (time.perf_counter() - t0, res)
    ebar = jnp.asarray(admissible_bounds(err, sched, 3))  # the falsifier's bound over each piece
    t_peer, m_peer = peer(dyn, table, ebar, rover.failure, states, N, dt, K)
    print(f"Monte Carlo, {S} states x {N} samples x {K} pieces (rover, MPC table on {table.grid.shape}, "
          f"{os.cpu_count()} cores)")
    print(f"  peer (threefry + RK4, control per stage): {steps / t_peer:.3g} steps/s ({t_peer:.1f} s), "
          f"{int((m_peer <= 0).sum())} states with min l <= 0 (not replayed)")
    full = 100 * 100 * 10_000 * K
    for label, (t, res) in runs.items():
        print(f"  rovercore {label}: {steps / t:.3g} steps/s ({t:.1f} s) -> {t_peer / t:.2f}x the peer, "
              f"{runs['jax'][0] / t:.2f}x rovercore jax; {int(res.falsified.sum())} falsified; "
              f"the paper's default at this rate: {full / (steps / t) / 60:.0f} min")
    same = [np.array_equal(runs["jax"][1].falsified, r.falsified) for r in (v[1] for v in runs.values())]
    print(f"  falsified states identical on every rovercore backend: {all(same)} "
          f"(same random stream; the peer's is another, same distribution)")


if __name__ == "__main__":
    main()
