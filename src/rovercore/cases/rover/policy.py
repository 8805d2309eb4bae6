"""The NN imitation of the MPC table (fit, then DAgger rounds) and its runs under perfect estimation."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass

import jax
import jax.numpy as jnp
import numpy as np

from ... import _util
from ...controllers import MLPController, TabulatedController
from ...controllers.training import dagger
from ...falsify import trajectories
from .. import cache
from .config import STARTS, RoverConfig, RoverProblem, failure, problem
from .missions import perfect_estimation_mission

__all__ = ["nn_policy", "Imitation", "imitation", "NominalRuns", "nominal_runs"]

_VISIT_DT = 0.05  # s between the recorded states of a DAgger rollout


def _visited_states(cfg: RoverConfig, table: TabulatedController, dynamics, net, round_index: int) -> np.ndarray:
    """(K, 3) states the NN's own closed loop (perfect estimation) visits in DAgger round
    ``round_index``, inside the table's domain; the states up to a rollout's first collision
    enter ``cfg.nn_dagger_failure_weight`` extra times."""
    rng = np.random.default_rng([cfg.seed, 7, round_index])
    x0 = rng.uniform(cfg.lo, cfg.hi, (cfg.nn_dagger_starts, 3)).astype(np.float32)
    x0 = x0[np.asarray(jax.vmap(failure)(jnp.asarray(x0))) > 0]
    x0 = np.concatenate([x0, np.asarray(STARTS, np.float32)])
    paths = trajectories(dynamics, net, x0, cfg.nn_dagger_horizon, _VISIT_DT)[:, 1:]
    ls = np.asarray(jax.vmap(jax.vmap(failure))(jnp.asarray(paths)))
    first = np.where(np.any(ls <= 0, 1), np.argmax(ls <= 0, 1), -1)
    steps = np.arange(paths.shape[1])
    before_collision = (first[:, None] >= 0) & (steps[None] <= first[:, None])
    xs = np.concatenate([paths.reshape(-1, 3)] + [paths[before_collision]] * cfg.nn_dagger_failure_weight)
    xs = np.asarray(table.grid.wrap(xs[np.all(np.isfinite(xs), 1)]))
    lo, hi = np.asarray(table.grid.lo), np.asarray(table.grid.hi)
    keep = np.all((xs[:, :2] >= lo[:2]) & (xs[:, :2] <= hi[:2]), 1)
    return xs[keep]


def nn_policy(cfg: RoverConfig, table: TabulatedController) -> tuple[MLPController, dict, bool]:
    """(network, training report, cache hit): the NN imitation of the MPC table, a fit to the
    table's nodes, then DAgger rounds on the states the NN's own closed loop (perfect
    estimation) visits, labelled by the table. Cached under ``cfg.cache_dir`` as
    ``nn-<key>.npz`` (weights) and ``nn-<key>.json`` (report)."""
    key = cache.key("nn", cfg.nn_hidden, cfg.nn_epochs, cfg.seed, np.asarray(table.table), cfg.nn_dagger_rounds,
                    cfg.nn_dagger_starts, cfg.nn_dagger_epochs, cfg.nn_dagger_horizon, cfg.nn_dagger_failure_weight,
                    cfg.lo, cfg.hi)
    path = None if cfg.cache_dir is None else os.path.join(cfg.cache_dir, f"nn-{key}")
    if path and os.path.exists(path + ".npz"):
        with open(path + ".json") as fh:
            report = json.load(fh)
        return MLPController.load(path + ".npz"), report, True
    dynamics = problem(cfg).dynamics
    nodes = table.grid.states(np.float32).reshape(-1, 3)
    label = jax.jit(jax.vmap(lambda tab, x: table.grid.interpolate(tab, x, out_of_bounds="nan"), (None, 0)))

    def expert(states):
        return np.asarray(label(table.table, jnp.asarray(states)))

    net, report = dagger(expert, nodes, np.asarray(table.table).reshape(-1, 1),
                         lambda student, r: _visited_states(cfg, table, dynamics, student, r),
                         rounds=cfg.nn_dagger_rounds, round_epochs=cfg.nn_dagger_epochs, seed=cfg.seed,
                         progress=cfg.progress, hidden=cfg.nn_hidden, periodic_inputs=(2,), epochs=cfg.nn_epochs,
                         batch_size=1024, u_lo=[-1.0], u_hi=[1.0], name="NN imitation of the MPC")
    if path:
        os.makedirs(cfg.cache_dir, exist_ok=True)
        # the report first: the weights' file marks a complete entry
        _util.write_json(path + ".json", report)
        net.save(path + ".npz")  # written atomically by MLPController.save
    return net, report, False


@dataclass(frozen=True)
class Imitation:
    """The NN imitation stage: the network, its training report and whether it came from the cache."""

    network: MLPController
    training: dict
    cache_hit: bool

    def to_json(self) -> dict:
        """{"nn_mse": the validation MSE, "nn_training": the report, "cache": "hit" or "computed"}."""
        return {"nn_mse": self.training.get("val_mse"), "nn_training": self.training,
                "cache": "hit" if self.cache_hit else "computed"}


def imitation(cfg: RoverConfig, table: TabulatedController) -> Imitation:
    """``nn_policy`` as a stage result."""
    net, report, hit = nn_policy(cfg, table)
    return Imitation(net, report, hit)


@dataclass(frozen=True)
class NominalRuns:
    """The NN under perfect estimation from the six starts: each run to its mission's end.

    ``runs``: per start {"x0", "collided", "reached_goal", "x" (K, 3) list}."""

    runs: tuple
    duration: float
    goal_radius: float

    def to_json(self) -> dict:
        """The summary's ``nn_nominal``: how many runs reach the goal and collide."""
        return {"reached_goal": int(sum(r["reached_goal"] for r in self.runs)),
                "collisions": int(sum(r["collided"] for r in self.runs)), "duration_s": self.duration,
                "goal_radius_m": self.goal_radius}


def nominal_runs(cfg: RoverConfig, prob: RoverProblem, net) -> NominalRuns:
    """The NN's zero-error runs from ``STARTS`` over ``cfg.nominal_duration`` s: it should reach
    the goal around the obstacles."""
    runs = []
    for x0 in STARTS:
        r, end, reached, collided, _ = perfect_estimation_mission(prob.dynamics, net, x0, cfg.nominal_duration, cfg)
        runs.append({"x0": list(x0), "collided": collided, "reached_goal": reached, "x": r.x[:end].tolist()})
    return NominalRuns(tuple(runs), cfg.nominal_duration, cfg.goal_radius)
