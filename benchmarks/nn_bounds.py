"""NN bounds: CROWN throughput, tightness of control sets, and a 10^6-cell control set.

1. Throughput of CROWN cell bounds for a 3-128-128-1 ReLU net (cells/s), with IBP and
   a straightforward one-box-at-a-time NumPy CROWN (the peer, measured on a sample).
2. Tightness: mean control-set width clamped to [-1, 1] for error half-widths
   (0.5, 0.5, 0.1) on a trained 3-128-128-1 net over the rover domain (the paper's
   appendix recipe: 500,000 random states labelled by the single-obstacle MPC): per-cell
   window (whole grid cells, and cells split by ``with_bounds(cell_subdivision="auto")``) vs one
   CROWN call per box vs one CROWN-IBP call per box vs IBP vs a sampled inner estimate.
3. Control set of the net on a 100^3 grid (10^6 cells) for all 100 time slices of the
   rover error growth (0.1 t, 0.1 t, 0.02 t).

    python benchmarks/nn_bounds.py [--n 100] [--slices 100]
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import time

import json

import jax
import numpy as np

import rovercore as rc
from rovercore.bounds import nn
from rovercore.cases import cache
from rovercore.cases.rover.mpc import RoverMPC
from rovercore.controllers.mlp import MLPController
from rovercore.controllers.training import fit_mlp

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "tests"))
from test_nn import numpy_crown, random_net  # noqa: E402  (the tests folder, put on the path above)


def trained_net(seed=0, n_states=500_000, epochs=150, cache_dir="runs/cache"):
    """A 3-128-128-1 ReLU net on the raw state imitating the single-obstacle MPC of the
    set-comparison case (obstacle (16, 0), radius 1, margin 0.5), as in the paper's appendix
    (500,000 random states; cosine learning-rate decay). Cached by its recipe."""
    mpc = RoverMPC(obstacles=((16.0, 0.0, 1.0),), margin=0.5)
    report = {}

    def compute():
        rng = np.random.default_rng(seed)
        X = rng.uniform([0, -5, -np.pi], [20, 5, np.pi], (n_states, 3)).astype(np.float32)
        Y, _ = mpc.table(X, progress=False)
        net, rep = fit_mlp(X, Y, hidden=(128, 128), epochs=epochs, batch_size=1024, learning_rate=2e-3,
                           patience=15, progress=False, u_lo=[-1], u_hi=[1], schedule="cosine")
        report.update(val_mse=rep.val_mse, epochs=rep.epochs)
        return net

    def save(net, path):
        net.save(path)
        cache.save_json(report, path + ".json")

    def load(path):
        with open(path + ".json") as fh:
            report.update(json.load(fh))
        return MLPController.load(path)

    key = cache.key("bench-net", str(mpc), seed, n_states, epochs)
    net, _ = cache.cached(cache_dir, "bench-net", key, compute, save, load)
    return net, report


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--n", type=int, default=100)
    ap.add_argument("--slices", type=int, default=100)
    ap.add_argument("--repeats", type=int, default=7, help="throughput repeats (median reported)")
    args = ap.parse_args()

    # 1. throughput
    net = random_net(0, [3, 128, 128, 1], "relu")
    rng = np.random.default_rng(0)
    N = 200_000
    lo = rng.uniform(-1, 1, (N, 3)).astype(np.float32)
    hi = lo + np.array([0.2, 0.1, 0.063], np.float32)
    nn.crown(net, lo[:4096], hi[:4096])
    nn.ibp(net, lo[:10], hi[:10])
    k = 200
    # this VM's speed drifts by up to 2-3x within minutes: interleave our runs and the peer's
    # and report the median and the spread of several repeats rather than one timing
    r_crown, r_ibp, r_np = [], [], []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(nn.crown(net, lo, hi))
        r_crown.append(N / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        jax.block_until_ready(nn.ibp(net, lo, hi))
        r_ibp.append(N / (time.perf_counter() - t0))
        t0 = time.perf_counter()
        for b in range(k):
            numpy_crown(net, lo[b].astype(np.float64), hi[b].astype(np.float64))
        r_np.append(k / (time.perf_counter() - t0))
    med = lambda r: float(np.median(r))
    print("1. CROWN cell bounds, 3-128-128-1 ReLU")
    print(f"   rovercore CROWN: {med(r_crown):10.0f} cells/s median of {args.repeats} "
          f"(min {min(r_crown):.0f}, max {max(r_crown):.0f}; target >= 100,000)   (IBP {med(r_ibp):.0f} cells/s)")
    print(f"   NumPy one-box CROWN peer: {med(r_np):10.0f} boxes/s median (min {min(r_np):.0f}, max {max(r_np):.0f})"
          f"  -> ratio of medians {med(r_crown) / med(r_np):.0f}x")
    try:
        import auto_LiRPA  # noqa: F401
        print("   auto_LiRPA is importable (not benchmarked here)")
    except ImportError:
        print("   auto_LiRPA not installed (its PyPI release needs torch < 1.13)")

    # 2. tightness
    tnet, rep = trained_net()
    print(f"\n2. tightness on a 3-128-128-1 net trained on the single-obstacle MPC (validation MSE "
          f"{rep['val_mse']:.4f}, {rep['epochs']} epochs)")
    grid = rc.Grid([0, -5, -np.pi], [20, 5, np.pi], [args.n, args.n, args.n], periodic_dims=2)
    ebar = np.array([0.5, 0.5, 0.1])
    t0 = time.perf_counter()
    cs = rc.control_set(tnet, rc.BoxError(ebar), grid, progress=False)
    t_cells = time.perf_counter() - t0
    t0 = time.perf_counter()
    cs_split = rc.control_set(tnet.with_bounds(cell_subdivision="auto"), rc.BoxError(ebar), grid, progress=False)
    t_split = time.perf_counter() - t0
    sub = rng.choice(grid.size, 2000, replace=False)
    x = grid.states(np.float32).reshape(-1, 3)[sub]
    e32 = ebar.astype(np.float32)
    cl, cu = nn.crown(tnet, x - e32, x + e32)
    kl, ku = nn.crown_ibp(tnet, x - e32, x + e32)
    il, iu = nn.ibp(tnet, x - e32, x + e32)
    # inner estimate: 4000 uniform samples plus the 8 corners of each box
    samples = x[:, None] + rng.uniform(-1, 1, (2000, 4000, 3)) * ebar
    corners = np.array(np.meshgrid(*[[-1, 1]] * 3, indexing="ij")).reshape(3, -1).T
    samples = np.concatenate([samples, x[:, None] + corners[None] * ebar], 1).astype(np.float32)
    ys = np.asarray(tnet(samples))[..., 0]
    inner = ys.max(1) - ys.min(1)
    clip = lambda a: np.clip(np.asarray(a)[:, 0], -1, 1)
    width = lambda c: (np.asarray(c.hi[0, ..., 0]).reshape(-1) - np.asarray(c.lo[0, ..., 0]).reshape(-1))[sub]
    w_cells, w_split = width(cs), width(cs_split)
    w_box, w_kibp, w_ibp = clip(cu) - clip(cl), clip(ku) - clip(kl), clip(iu) - clip(il)
    print(f"   mean width: per-cell window {w_cells.mean():.4f} | split cells "
          f"{'x'.join(map(str, cs_split.provenance['stats']['cell_subdivision']))} {w_split.mean():.4f} | "
          f"one CROWN per box {w_box.mean():.4f} | one CROWN-IBP per box {w_kibp.mean():.4f} | one IBP per box "
          f"{w_ibp.mean():.4f} | sampled inner {inner.mean():.4f}")
    for name, w in (("per-cell", w_cells), ("split cells", w_split)):
        print(f"   {name}: / sampled = {w.mean() / inner.mean():.2f}x (target <= 1.5); box CROWN / {name} = "
              f"{w_box.mean() / w.mean():.2f}x (target >= 1.5); box CROWN-IBP / {name} = "
              f"{w_kibp.mean() / w.mean():.2f}x")
    print(f"   whole interval [-1, 1]: split cells {np.mean(w_split >= 2 - 1e-6):.1%}, CROWN box "
          f"{np.mean(w_box >= 2 - 1e-6):.1%}, CROWN-IBP box {np.mean(w_kibp >= 2 - 1e-6):.1%}, IBP box "
          f"{np.mean(w_ibp >= 2 - 1e-6):.1%}")
    print(f"   ({args.n}^3 grid: per-cell control set {t_cells:.1f} s, split cells {t_split:.1f} s)")

    # 3. control set over all time slices
    times = np.linspace(0, 5, args.slices)
    t0 = time.perf_counter()
    cs = rc.control_set(tnet, rc.GrowingBoxError([0.1, 0.1, 0.02]), grid, times, progress=False)
    jax.block_until_ready(cs.lo)
    t_all = time.perf_counter() - t0
    print(f"\n3. control set, {args.n}^3 grid x {args.slices} slices: {t_all:.1f} s "
          f"({cs.provenance['stats']['cells_bounded']} cells bounded; target < 30 s), peak RSS "
          f"{resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024:.0f} MB")


if __name__ == "__main__":
    main()
