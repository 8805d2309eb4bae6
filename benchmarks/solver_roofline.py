"""Roofline of the HJ solver's Runge-Kutta stage: how far the steady state is from this host's limits.

For the taxiing closed loop of ``solver_vs_hj_reachability.py`` (WENO5 + TVD-RK3, BRT) on n^3:

* operations per node and stage, counted two ways: from the scheme (every elementwise
  operation of the traced stage, weighted by its array's size over the node count; divisions
  apart) and from XLA's cost analysis of the compiled stage (flops, bytes accessed);
* the achieved steady rate: a solve over ``--horizon`` s, best of ``--repeats`` calls, in ns
  per node and stage, GFLOP/s and GB/s; the same for the grid layout (no merged rows) and
  for hj_reachability on the same problem and grid, in this process;
* this host's measured peaks: a float32 matmul (XLA/Eigen, both cores), a vectorised
  elementwise FMA kernel (what a fused stencil loop can reach), a division kernel, and a
  stream triad (DRAM-sized and cache-sized);
* the lower bounds on a stage from each peak, and the gaps: achieved / bound, and what the
  8x target against hj_reachability asks for.

    python benchmarks/solver_roofline.py --n 76
    python benchmarks/solver_roofline.py --n 76 --n 101 --json roofline.json
"""

from __future__ import annotations

import json
import time

import jax
import jax.extend as jex
import jax.numpy as jnp
import numpy as np
from _solver_runs import commit, grid_sizes, load, taxi_hj, taxi_rovercore, timed

from rovercore.hj import SolverSettings
from rovercore.hj.solve import FixedTerms, _alpha, _dvdt, _dvdt_merged, _max_step, _merge_terms, _merged_layout

ARITHMETIC = {"add", "sub", "mul", "div", "max", "min", "neg", "abs", "sign", "integer_pow", "square",
              "select_n", "sqrt", "rsqrt", "exp", "log", "tan", "sin", "cos", "pow", "add_any"}
COMPARE = {"lt", "le", "gt", "ge", "eq", "ne", "and", "or", "not"}


CLOCK = {"wall": time.perf_counter, "cpu": time.process_time}


def best_of(fn, repeats: int) -> dict:
    """Fastest wall seconds and fastest CPU seconds (this process, all its threads) of
    ``repeats`` calls after one warm-up call. On a shared host the CPU seconds are the
    steadier measure of the work: time-slicing stretches the wall clock, not them."""
    jax.block_until_ready(fn())
    best = {k: float("inf") for k in CLOCK}
    for _ in range(repeats):
        start = {k: c() for k, c in CLOCK.items()}
        jax.block_until_ready(fn())
        for k, c in CLOCK.items():
            best[k] = min(best[k], c() - start[k])
    return best


# ----------------------------------------------------------------------------- peaks
def peaks(repeats: int) -> dict:
    """This host's measured limits (both cores, float32, through XLA as the solver is)."""
    out = {}
    a = jnp.asarray(np.random.default_rng(0).standard_normal((1024, 1024)), jnp.float32)
    mm = jax.jit(lambda a: a @ a)
    per = lambda work, t: {k: work / v / 1e9 for k, v in t.items()}  # noqa: E731  (giga-units per second)
    out["matmul_gflops"] = per(2 * 1024 ** 3, best_of(lambda: mm(a), repeats))

    x = jnp.linspace(0.1, 0.9, 1 << 16, dtype=jnp.float32)  # 256 kB: resident in L2

    def fma_chains(x):
        # 8 independent Horner chains of 32 multiply-adds: 512 flops per element, one load
        acc = []
        for c in range(8):
            y = x + 0.01 * c
            for _ in range(32):
                y = y * 0.999 + 0.001
            acc.append(y)
        return sum(acc)

    f = jax.jit(fma_chains)
    out["elementwise_gflops"] = per(512 * x.size, best_of(lambda: f(x), repeats * 5))

    def divisions(x):
        # 16 independent divisions (and 31 additions) per element
        return sum(1.0 / (x + float(k)) for k in range(1, 17))

    f = jax.jit(divisions)
    out["division_gdivs"] = per(16 * x.size, best_of(lambda: f(x), repeats * 5))

    triad = jax.jit(lambda a, b: a + 1.5 * b)
    for name, size in (("dram", 1 << 24), ("cache", 1 << 18)):  # 64 MB and 1 MB arrays
        u = jnp.ones(size, jnp.float32)
        w = jnp.full(size, 2.0, jnp.float32)
        out[f"triad_{name}_gbs"] = per(12 * size, best_of(lambda: triad(u, w), repeats * (1 if name == "dram" else 5)))
    return out


# ----------------------------------------------------------------------------- counts
def _count(jaxpr, nodes: int, acc: dict) -> None:
    """Add the elementwise operations of ``jaxpr`` (nested calls too) per node to ``acc``."""
    for eqn in jaxpr.eqns:
        inner = [p for p in eqn.params.values() if isinstance(p, (jex.core.Jaxpr, jex.core.ClosedJaxpr))]
        if inner:
            for sub in inner:
                _count(getattr(sub, "jaxpr", sub), nodes, acc)
            continue
        name = eqn.primitive.name
        size = sum(int(np.prod(v.aval.shape)) for v in eqn.outvars) / nodes
        if name in ARITHMETIC:
            acc["ops"] += size
            if name == "div":
                acc["divisions"] += size
        elif name in COMPARE:
            acc["compares"] += size


def stage_program(n: int, layout: str):
    """(jitted stage v -> v + h dV/dt, its input, nodes, layout used) for the taxiing loop."""
    _, ham, grid, l = taxi_rovercore(n)
    settings = SolverSettings.with_accuracy("very_high", layout=layout)
    x = grid.coordinates(jnp.float32)
    pre = ham.precompute(x, ham.params)
    coeffs = ham.coefficients(jnp.float32(0.0), x, ham.params, pre)
    alpha = _alpha(settings, ham, coeffs)
    fixed = FixedTerms.every_term(coeffs, alpha, _max_step(grid, alpha, settings.cfl))
    lay = _merged_layout(settings, grid, ham, fixed)
    v = jnp.asarray(l, jnp.float32)
    h = jnp.float32(0.01)
    if lay is None:
        def stage(v, c, a):
            return v - h * _dvdt(settings, grid, ham, c, a, v, -1.0, True)
        args = (v, coeffs, alpha)
    else:
        c, a = _merge_terms(lay, grid, coeffs, alpha)

        def stage(v, c, a):
            return v - h * _dvdt_merged(settings, grid, lay, ham, c, a, v, -1.0, True)
        args = (lay.to_state(v), c, a)
    return stage, args, int(np.prod(grid.shape)), "merged" if lay is not None else "grid"


def counts(n: int, layout: str) -> dict:
    """Operations per node and stage from the traced scheme and from XLA's cost analysis."""
    stage, args, nodes, used = stage_program(n, layout)
    acc = {"ops": 0.0, "divisions": 0.0, "compares": 0.0}
    _count(jax.make_jaxpr(stage)(*args).jaxpr, nodes, acc)
    cost = jax.jit(stage).lower(*args).compile().cost_analysis()
    cost = cost[0] if isinstance(cost, (list, tuple)) else cost
    return {"layout": used, "scheme_ops_per_node": acc["ops"], "scheme_divisions_per_node": acc["divisions"],
            "scheme_compares_per_node": acc["compares"],
            "xla_flops_per_node": float(cost.get("flops", float("nan"))) / nodes,
            "xla_bytes_per_node": float(cost.get("bytes accessed", float("nan"))) / nodes}


def steady(n: int, horizon: float, repeats: int) -> dict:
    """ns per node and stage of rovercore (both layouts) and hj_reachability, same run."""
    out = {}
    for layout in ("auto", "grid"):
        run, *_ = taxi_rovercore(n, SolverSettings.with_accuracy("very_high", layout=layout), horizon=horizon)
        steps = int(run()[2])
        t = best_of(run, repeats)
        out[f"rovercore_{layout}_ns"] = {k: 1e9 * v / (3 * steps * n ** 3) for k, v in t.items()}
        out["steps"] = steps
    hj_run = taxi_hj(n, horizon=horizon)
    # per rovercore's step count: hj_reachability's own count is not exposed (its CFL rule is the same)
    t = best_of(hj_run, repeats)
    out["hj_reachability_ns"] = {k: 1e9 * v / (3 * out["steps"] * n ** 3) for k, v in t.items()}
    return out


def main():
    def extra(ap):
        ap.add_argument("--horizon", type=float, default=2.0, help="seconds of the timed solves (default 2)")
        ap.add_argument("--repeats", type=int, default=3)
        ap.add_argument("--json", help="write the numbers here")

    sizes, args = grid_sizes(__doc__, extra)
    print(f"commit {commit()}, {load()}")
    pk = peaks(args.repeats)
    for clock in CLOCK:
        print(f"peaks ({clock} clock): matmul {pk['matmul_gflops'][clock]:.1f} GFLOP/s, vectorised elementwise "
              f"FMA {pk['elementwise_gflops'][clock]:.1f} GFLOP/s, divisions {pk['division_gdivs'][clock]:.2f} G/s, "
              f"triad {pk['triad_dram_gbs'][clock]:.1f} GB/s (64 MB), {pk['triad_cache_gbs'][clock]:.1f} GB/s (1 MB)")
    report = {"commit": commit(), "load_start": load(), "peaks": pk, "grids": []}
    for n in sizes:
        row = {"n": n, "auto": counts(n, "auto"), "grid": counts(n, "grid"), **steady(n, args.horizon, args.repeats)}
        c = row["auto"]
        flops, divs, by = c["xla_flops_per_node"], c["scheme_divisions_per_node"], c["xla_bytes_per_node"]
        row["load_end"] = load()
        print(f"\n{n}^3 ({row['steps']} RK3 steps over {args.horizon} s; {row['load_end']}), layout {c['layout']}:")
        print(f"  per node and stage: {c['scheme_ops_per_node']:.0f} operations in the scheme "
              f"({c['scheme_divisions_per_node']:.0f} divisions, {c['scheme_compares_per_node']:.0f} compares); "
              f"XLA: {flops:.0f} flops, {by:.0f} bytes accessed (grid layout: {row['grid']['xla_flops_per_node']:.0f} "
              f"flops, {row['grid']['xla_bytes_per_node']:.0f} bytes)")
        row["bounds_ns"], row["target_8x_ns"] = {}, {}
        for clock in CLOCK:
            t = row["rovercore_auto_ns"][clock]
            bounds = {"matmul": flops / pk["matmul_gflops"][clock],
                      "elementwise": flops / pk["elementwise_gflops"][clock],
                      "divisions": divs / pk["division_gdivs"][clock],
                      "cache": by / pk["triad_cache_gbs"][clock], "dram": by / pk["triad_dram_gbs"][clock]}
            row["bounds_ns"][clock] = bounds  # ns per node and stage
            hj = row["hj_reachability_ns"][clock]
            row["target_8x_ns"][clock] = hj / 8
            compute = max(bounds["elementwise"], bounds["divisions"])
            print(f"  {clock} clock: achieved {t:.2f} ns per node and stage = {flops / t:.1f} GFLOP/s, "
                  f"{by / t:.1f} GB/s (grid layout {row['rovercore_grid_ns'][clock]:.2f} ns; hj_reachability "
                  f"{hj:.2f} ns: {hj / t:.2f}x)")
            print("    lower bounds (ns per node and stage): " + ", ".join(f"{k} {v:.2f}" for k, v in bounds.items()))
            print(f"    gap: achieved / compute bound (elementwise FMA, divisions) {t / compute:.1f}x, / matmul "
                  f"bound {t / bounds['matmul']:.1f}x, / cache-bandwidth bound {t / bounds['cache']:.1f}x; "
                  f"8x hj_reachability needs {hj / 8:.2f} ns ({8 * t / hj:.2f}x faster than now)")
        report["grids"].append(row)
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(report, fh, indent=2)


if __name__ == "__main__":
    main()
