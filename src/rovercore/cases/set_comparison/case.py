"""HJ verification against set-based NN-control-system verification (the paper's Appendix A,
"Comparison with Set-Based NNCS Verification").

Dubins car (v = 1 m/s, |w| <= 1 rad/s), one obstacle (16, 0) of radius 1, goal (20, 0),
fixed perception error (0.5 m, 0.5 m, 0.1 rad), grid 100^3 over [0, 20] x [-5, 5] x
[-pi, pi) (theta periodic), a pure ReLU MLP 3-128-128-1 on the raw state imitating the
single-obstacle MPC (margin 0.5) on 500,000 random states. BRT volumes for
T = 0.5 ... 2.5 s and 5 s by:

1. ``rovercore``: per-cell CROWN control set + window, intersected with the box bound
   (both are sound; on coarse grids a window of whole cells reaches past the error box
   and the box bound is the tighter one), HJ BRT (conservative);
2. ``box_crown``: one CROWN call per whole error box (the paper's pipeline), HJ BRT;
   ``box_crown_ibp``: one CROWN-IBP call per box (IBP intermediates, CROWN output: what
   the authors' code ran); ``box_ibp``: one IBP call per box;
3. ``immrax``: the set-based peer (``set_comparison.setbased``): interval / mixed-monotone
   embedding reachability of the time-reversed closed loop from the obstacle, boxes
   rasterised outward;
4. ``falsified``: the value-guided worst-case falsifier on the candidate nodes (the
   rovercore BRT and one node around it): nodes proven unsafe, a lower bound on the
   true BRT.

One HJ solve per method covers all horizons: the problem is time-invariant, so the
BRT for horizon T is {V(x, time to go T) <= 0} of the longest solve.

Leaving the grid: the comparison's problem is the rover's Dubins car with one obstacle
(Appendix A uses the car of paper section 6.2, whose set-up does not count leaving the
domain as failure), and its peers compute the set that reaches the obstacle (NNV and immrax propagate the obstacle
backward; leaving the domain is no failure to them either). So the HJ solves use
verify(outside="exit"): the boundary is extrapolated and nothing outside the domain is
modelled. Counting the exit as failure would add every state that can leave within T
to the BRT and compare a different set with the published volumes.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, replace

import jax.numpy as jnp
import numpy as np
from scipy.ndimage import binary_dilation

from ... import falsify
from ..._util import stage, write_json
from ...bounds import control_set
from ...controllers import MLPController
from ...controllers.training import fit_mlp
from ...dynamics import ControlAffineDynamics
from ...grid import Grid
from ...perception import BoxError
from ...systems import dubins_car
from ...verification import Verification, verify
from .. import cache
from ..rover.mpc import RoverMPC
from . import report, setbased
from .result import IMMRAX_ANSWER, FALSIFIED_ANSWER, METHODS, PUBLISHED, SetComparisonResult, table_rows

__all__ = ["SetComparisonConfig", "SetComparisonResult", "run", "quick", "PUBLISHED", "METHODS", "table_rows",
           "training_data", "network", "hj_brts", "immrax_masks", "falsified_masks", "volumes"]

# method -> (NetworkBounds method, bound engine) of its control set
PIPELINES = {"rovercore": ("cells+box", "crown"), "box_crown": ("box", "crown"),
             "box_crown_ibp": ("box", "crown_ibp"), "box_ibp": ("box", "ibp")}
# (a, b): a's BRT is expected inside b's at every horizon (sound methods nest)
ORDERINGS = (("falsified", "rovercore"), ("rovercore", "box_crown"), ("box_crown", "box_crown_ibp"),
             ("box_crown_ibp", "box_ibp"), ("rovercore", "immrax"))


@dataclass(frozen=True)
class SetComparisonConfig:
    """The appendix's set-up (units: m, rad, s) and the budget of each method.

    Attributes:
        grid, lo, hi: nodes per axis and the domain (p_x, p_y, theta); theta is periodic.
        obstacle: centre x, y and radius (m); goal: (x, y) of the MPC expert (m).
        error: perception error half-widths (m, m, rad), constant in time.
        horizons: the BRT horizons T (s).
        accuracy: the HJ solver's accuracy preset.
        n_train, mpc_margin, nn_hidden, nn_epochs: the imitation network's training data
            (states labelled by the single-obstacle MPC with that obstacle margin, m), hidden
            widths and epochs.
        immrax_xy, immrax_theta, immrax_dt: the set-based peer's partition of the obstacle
            (bounding square split immrax_xy x immrax_xy, immrax_theta heading slices) and its
            Euler step (s).
        falsify_dt, falsify_search: the falsifier's step (s) and whether it searches inside
            the error box on top of its corners.
        cache_dir: where the MPC labels and the network are cached (None: recompute).
        seed: seeds the training states and the network; progress: show progress bars.
    """

    grid: tuple[int, int, int] = (100, 100, 100)
    lo: tuple[float, float, float] = (0.0, -5.0, -np.pi)
    hi: tuple[float, float, float] = (20.0, 5.0, np.pi)
    obstacle: tuple[float, float, float] = (16.0, 0.0, 1.0)  # centre x, y (m), radius (m)
    goal: tuple[float, float] = (20.0, 0.0)
    error: tuple[float, float, float] = (0.5, 0.5, 0.1)  # m, m, rad
    horizons: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 5.0)
    accuracy: str = "very_high"
    n_train: int = 500_000
    mpc_margin: float = 0.5
    nn_hidden: tuple[int, int] = (128, 128)
    nn_epochs: int = 30
    immrax_xy: int = 4  # the obstacle's bounding square split immrax_xy x immrax_xy
    immrax_theta: int = 100  # heading slices (the paper's NNV set-up)
    immrax_dt: float = 0.01
    falsify_dt: float = 0.02
    falsify_search: bool = False  # gradient search inside the box on top of the corners
    cache_dir: str | None = "runs/cache"
    seed: int = 0
    progress: bool = True

    def validate(self):
        """Raise ValueError naming a bad horizon, error bound or training-set size."""
        if not self.horizons or min(self.horizons) <= 0:
            raise ValueError(f"horizons must be positive, got {self.horizons}")
        if min(self.error) < 0 or not np.all(np.isfinite(self.error)):
            raise ValueError(f"the error bound must be finite and >= 0, got {self.error}")
        if self.n_train < 100:
            raise ValueError(f"n_train must be at least 100, got {self.n_train}")


def quick(config: SetComparisonConfig = SetComparisonConfig()) -> SetComparisonConfig:
    """A coarser, faster variant: a 51 x 51 x 40 grid, horizons up to 2.5 s, 30,000 training
    states, fewer immrax boxes with a longer step, accuracy "high"."""
    return replace(config, grid=(51, 51, 40), horizons=(0.5, 1.0, 1.5, 2.0, 2.5), n_train=30_000, nn_epochs=25,
                   immrax_xy=2, immrax_theta=40, immrax_dt=0.02, accuracy="high")


def _failure(cfg):
    cx, cy, r = (float(v) for v in cfg.obstacle)

    def l(x):
        return jnp.hypot(x[0] - cx, x[1] - cy) - r

    return l


# ------------------------------------------------------------------ stages
def training_data(cfg: SetComparisonConfig) -> tuple[dict, bool]:
    """({"X": (n_train, 3) uniform random states, "Y": (n_train,) the single-obstacle MPC's first
    control (rad/s)}, whether it came from the cache)."""
    mpc = RoverMPC(obstacles=(tuple(cfg.obstacle),), goal=tuple(cfg.goal), margin=cfg.mpc_margin)
    data_key = cache.key("set-comparison-data", asdict(mpc), cfg.n_train, cfg.seed, cfg.lo, cfg.hi)

    def compute():
        rng = np.random.default_rng(cfg.seed)
        X = rng.uniform(cfg.lo, cfg.hi, (cfg.n_train, 3)).astype(np.float32)
        Y, _ = mpc.table(X, progress=cfg.progress)
        return {"X": X, "Y": np.asarray(Y, np.float32).reshape(-1)}

    return cache.cached(cfg.cache_dir, "setcmp-data", data_key, compute, cache.save_npz,
                        lambda p: dict(np.load(p, allow_pickle=False)))


def network(cfg: SetComparisonConfig, data: dict) -> tuple[MLPController, dict, bool]:
    """(the pure ReLU 3-128-128-1 imitation net on the raw state, its training report, whether
    it came from the cache)."""
    net_key = cache.key("set-comparison-nn", cfg.nn_hidden, cfg.nn_epochs, cfg.seed, np.asarray(data["X"]),
                  np.asarray(data["Y"]))
    path = None if cfg.cache_dir is None else os.path.join(cfg.cache_dir, f"setcmp-nn-{net_key}")
    if path and os.path.exists(path + ".npz"):
        with open(path + ".json") as fh:
            return MLPController.load(path + ".npz"), json.load(fh), True
    net, rep = fit_mlp(data["X"], data["Y"], hidden=cfg.nn_hidden, epochs=cfg.nn_epochs, batch_size=1024,
                       learning_rate=2e-3, patience=10, seed=cfg.seed, u_lo=[-1.0], u_hi=[1.0],
                       progress=cfg.progress, name="ReLU imitation of the single-obstacle MPC")
    training = rep.to_dict()
    if path:
        os.makedirs(cfg.cache_dir, exist_ok=True)
        net.save(path + ".npz")
        write_json(path + ".json", training)
    return net, training, False


def hj_brts(cfg: SetComparisonConfig, grid: Grid, dynamics: ControlAffineDynamics, net: MLPController,
            error: BoxError, failure, horizons: tuple[float, ...], timings: dict):
    """One control set and one HJ solve per pipeline of ``PIPELINES``.

    Returns (masks: method -> T -> bool BRT mask (grid.shape), verifications: method ->
    Verification, answers: method -> label). One solve covers every horizon: the problem is
    time-invariant, so the BRT for horizon T is {V(x, time to go T) <= 0} of the longest solve."""
    T_max = horizons[-1]
    forward = [T_max - T for T in horizons]
    masks, verifications, answers = {}, {}, {}
    for name, (how, bound) in PIPELINES.items():
        controller = net.with_bounds(method=how, bound=bound)
        with stage(timings, f"control_set_{name}"):
            controls = control_set(controller, error, grid, dynamics=dynamics, progress=cfg.progress)
        with stage(timings, f"hj_{name}"):
            ver = verify(dynamics, controller, error, grid, failure, T_max, times=forward, control_set=controls,
                         accuracy=cfg.accuracy,
                         saved_slices=int(round(T_max / 0.25)) + 1 if name == "rovercore" else 2,
                         progress=cfg.progress, outside="exit")
        masks[name] = {T: np.asarray(ver.brt(T_max - T)) for T in horizons}
        verifications[name] = ver
        answers[name] = ver.description["answer"] + f"; control set: {controls.method}"
    return masks, verifications, answers


def immrax_masks(cfg: SetComparisonConfig, grid: Grid, dynamics: ControlAffineDynamics, net: MLPController,
                 horizons: tuple[float, ...]):
    """Rasterised set-based BRTs: (masks: T -> bool (grid.shape), info about the partition and
    inclusions, (lo, hi) boxes (P, K + 1, 3) of the reversed-time tube)."""
    lo0, hi0 = setbased.obstacle_partition(cfg.obstacle[:2], cfg.obstacle[2], cfg.immrax_xy, cfg.immrax_theta,
                                           cfg.lo[2], cfg.hi[2])
    T_max = max(horizons)
    blo, bhi = setbased.reach_boxes(dynamics, net, cfg.error, lo0, hi0, T_max, cfg.immrax_dt,
                                    progress=cfg.progress)
    # the hull of consecutive boxes covers the motion between the Euler steps
    hlo = np.minimum(blo[:, :-1], blo[:, 1:])
    hhi = np.maximum(bhi[:, :-1], bhi[:, 1:])
    masks = {}
    for T in horizons:
        K = int(round(T / cfg.immrax_dt))
        masks[T] = setbased.rasterise(grid, hlo[:, :K], hhi[:, :K]) | setbased.rasterise(grid, lo0, hi0)
    info = {"initial_boxes": int(len(lo0)), "partition": f"bounding square of the obstacle split "
            f"{cfg.immrax_xy}x{cfg.immrax_xy} (boxes meeting the disc) x {cfg.immrax_theta} theta slices",
            "dt": cfg.immrax_dt, "integrator": "explicit Euler on immrax's embedding system",
            "inclusions": "immrax.natif (plant), immrax.crown (network over the perceived box), clamp to [-1, 1]",
            "rasterisation": "nodes whose cells meet the hull of consecutive boxes",
            "final_width_mean": np.mean(bhi[:, -1] - blo[:, -1], 0).tolist()}
    return masks, info, (blo, bhi)


def falsified_masks(cfg: SetComparisonConfig, grid: Grid, dynamics: ControlAffineDynamics, net: MLPController,
                    error: BoxError, failure, horizons: tuple[float, ...], brt: dict, verification: Verification):
    """The value-guided falsifier on the rovercore BRT ``brt`` (T -> mask) and one node around it.

    Returns (masks: T -> bool mask of the nodes proven unsafe within T, outside: "T" -> the
    falsified nodes outside the BRT beyond and without the grid's margin, candidates tried).
    A node falsified for T is falsified for every longer horizon."""
    T_max = horizons[-1]
    states = grid.states(np.float32).reshape(-1, 3)
    falsified = np.zeros(grid.shape, bool)
    masks, outside = {}, {}
    tried = 0
    for T in horizons:
        candidates = np.flatnonzero(binary_dilation(brt[T], iterations=1) & ~falsified)
        tried += len(candidates)
        if len(candidates):
            res = falsify.value_guided(dynamics, net, error, failure, states[candidates], verification, T,
                                       dt=cfg.falsify_dt, search=cfg.falsify_search, progress=cfg.progress)
            hit = np.zeros(grid.size, bool)
            hit[candidates[res.falsified]] = True
            falsified |= hit.reshape(grid.shape)
        masks[T] = falsified.copy()
        # soundness up to the grid's numerical error: falsified nodes whose V exceeds one
        # cell diagonal x |grad V| (falsify.soundness_report) must not exist
        ids = np.flatnonzero(falsified)
        # these nodes were falsified and replay-confirmed above (res.falsified)
        found = falsify.Falsification(states[ids], np.full(len(ids), -1.0, np.float32), np.empty((0,), np.float32),
                                      "value-guided", {}, cfg.falsify_dt, confirmed=np.ones(len(ids), bool))
        rep = falsify.soundness_report(verification, found, t=T_max - T)
        outside[f"{T:g}"] = {"beyond_margin": rep["falsified_outside_brt"],
                             "without_margin": int((falsified & ~brt[T]).sum()), "margin": rep["margin"]}
    return masks, outside, tried


def volumes(masks: dict, horizons: tuple[float, ...], cell_volume: float):
    """(volume: method -> (H,) m^2 rad, ratio to rovercore: method -> (H,), ordering: "T" ->
    {"a<=b": bool} for ``ORDERINGS``)."""
    volume = {m: [float(masks[m][T].sum() * cell_volume) for T in horizons] for m in METHODS}
    ratio = {m: [v / r if r > 0 else float("nan") for v, r in zip(volume[m], volume["rovercore"])] for m in METHODS}
    ordering = {f"{T:g}": {f"{a}<={b}": volume[a][i] <= volume[b][i] + 1e-12 for a, b in ORDERINGS}
                for i, T in enumerate(horizons)}
    return volume, ratio, ordering


# ------------------------------------------------------------------ the study
def run(cfg: SetComparisonConfig = SetComparisonConfig(), out: str | None = None) -> SetComparisonResult:
    """Run the comparison; write the run directory (``report.write_run``) when ``out`` is given."""
    cfg.validate()
    t_all = time.perf_counter()
    timings = {}
    grid = Grid(cfg.lo, cfg.hi, cfg.grid, periodic_dims=2)
    dynamics = dubins_car(1.0, 1.0)
    error = BoxError(list(cfg.error))
    failure = _failure(cfg)
    horizons = tuple(sorted(float(T) for T in cfg.horizons))

    with stage(timings, "mpc_labels"):
        data, data_hit = training_data(cfg)
    with stage(timings, "nn_training"):
        net, nn_report, nn_hit = network(cfg, data)
    masks, verifications, answers = hj_brts(cfg, grid, dynamics, net, error, failure, horizons, timings)
    with stage(timings, "immrax"):
        masks["immrax"], immrax_info, _ = immrax_masks(cfg, grid, dynamics, net, horizons)
    with stage(timings, "falsifier"):
        masks["falsified"], outside, tried = falsified_masks(cfg, grid, dynamics, net, error, failure, horizons,
                                                             masks["rovercore"], verifications["rovercore"])

    volume, ratio, ordering = volumes(masks, horizons, grid.cell_volume)
    timings["total_s"] = time.perf_counter() - t_all
    result = SetComparisonResult(
        config=cfg, horizons=horizons, volume=volume, ratio_to_rovercore=ratio, ordering=ordering,
        falsified_outside_rovercore=outside,
        rovercore_nodes_outside_box_crown={f"{T:g}": int((masks["rovercore"][T] & ~masks["box_crown"][T]).sum())
                                           for T in horizons},
        falsifier={"candidates_tried": tried, "method": "value-guided worst case on the rovercore BRT "
                   "and one node around it", "dt": cfg.falsify_dt},
        grid=grid.describe(), cell_volume=grid.cell_volume,
        scheme=", ".join(f"{k} {v}" for k, v in verifications["rovercore"].description["scheme"].items()),
        answers={**answers, "immrax": IMMRAX_ANSWER, "falsified": FALSIFIED_ANSWER},
        immrax=immrax_info, nn_training=nn_report,
        cache={"mpc_labels": "hit" if data_hit else "computed", "nn": "hit" if nn_hit else "computed"},
        timings=timings, masks=masks)
    if out is not None:
        report.write_run(out, result, grid)
        result = replace(result, run_dir=out)
    return result
