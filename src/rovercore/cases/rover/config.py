"""The rover problem (paper section 6.2): its scene, its configuration and the grids it is solved on.

Dubins rover (v = 1 m/s, |w| <= 1 rad/s) on [0, 20] x [-5, 5] x [-pi, pi) (theta periodic),
seven circular obstacles (l = distance to the nearest minus its radius), horizons 1..5 s,
perception error with the lights off growing as (0.1, 0.1, 0.02) t.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from ...dynamics import ControlAffineDynamics
from ...failure_sets import Discs
from ...grid import Grid
from ...perception import GrowingBoxError
from ...systems import dubins_car

__all__ = ["RoverConfig", "quick", "RoverProblem", "problem", "failure", "parallel_options", "OUTSIDE",
           "OUTSIDE_NOTE", "OBSTACLES", "GOAL", "STARTS"]

# Leaving the domain is not failure in the rover's problem (docs/concepts/domain.md): a run that
# leaves [0, 20] x [-5, 5] ends safely, so every solve uses verify(outside="exit"); the boundary
# stays extrapolated and a rover that leaves and would come back into an obstacle is not modelled.
OUTSIDE = "exit"
"""The rule for leaving the grid in every rover solve (``verify(outside=...)``)."""
OUTSIDE_NOTE = ("exit: leaving the domain is not failure (docs/concepts/domain.md); the boundary is "
                "extrapolated and nothing outside the domain is modelled")
"""What the summary records about the rule for leaving the grid."""

OBSTACLES = ((3.0, 2.0, 1.0), (6.0, -1.0, 0.3), (9.0, 0.8, 0.5), (12.0, -1.5, 0.7), (14.0, 1.0, 0.4),
             (17.0, -0.5, 0.6), (18.5, 1.5, 0.4))
"""The obstacles (c_x, c_y, r) in m."""
GOAL = (20.0, 0.0)
"""The goal (p_x, p_y) in m."""
STARTS = ((4.00, 0.50, 0.0), (4.35, 1.57, 0.0), (12.14, 0.77, 0.0), (14.30, -0.55, 0.0), (13.89, 3.56, 0.0),
          (9.60, 2.30, 0.0))
"""The six start states (p_x m, p_y m, theta rad) of the rollouts and the lights policy."""

failure = Discs(OBSTACLES)
"""l(x) (m): signed distance to the nearest obstacle; a typed set, so Monte Carlo can use its geometry."""


@dataclass(frozen=True)
class RoverConfig:
    """Every setting of a rover run; the defaults are the paper's (``quick`` gives a coarse run).

    Grid sizes are node counts, times in s, errors in (m, m, rad) per s of lights off.
    """

    grid: tuple[int, int, int] = (100, 100, 100)
    lo: tuple[float, float, float] = (0.0, -5.0, -np.pi)
    hi: tuple[float, float, float] = (20.0, 5.0, np.pi)
    horizons: tuple[float, ...] = (1.0, 2.0, 3.0, 4.0, 5.0)
    error_rate: tuple[float, float, float] = (0.1, 0.1, 0.02)
    time_slices: int = 100
    accuracy: str = "very_high"
    # the MPC table's control set jumps from "turn left" to "turn right" near theta = +-pi, where the
    # high-order schemes break the discrete maximum principle and V falls without bound; the limiter
    # keeps each step within the old neighbourhood range (SolverSettings.max_principle). First order
    # is stable too, but its diffusion shrinks the BRT until the falsifiers break states outside it.
    max_principle: bool = True
    nn_hidden: tuple[int, int] = (128, 128)
    nn_epochs: int = 60
    # DAgger (controllers.training.dagger): rounds of NN closed-loop states labelled by the table
    nn_dagger_rounds: int = 3
    nn_dagger_starts: int = 2000  # random starts per round (plus the six start states)
    nn_dagger_epochs: int = 10  # epochs per round, on all data so far
    nn_dagger_horizon: float = 10.0  # s of each closed-loop rollout, sampled every 0.05 s
    # the states of a rollout up to its first collision enter this many extra times: the NN's
    # failures are where it averaged the table's left/right decisions into "straight on"
    nn_dagger_failure_weight: int = 5
    mc_states: int = 100  # per axis on the theta = 0 slice
    mc_samples: int = 10_000
    adversarial_iterations: int = 60
    # starts besides the value-guided one: zero, then random signals (random starts found no state
    # the value-guided seed did not)
    adversarial_starts: int = 1
    # the value-guided falsifier also follows V of the table's exact-range control set (sharper
    # than the reported BRT's; its BRT is a diagnostic of the grid's conservatism, not the answer)
    exact_range_guide: bool = True
    dt: float = 0.01
    lights: bool = True
    lights_taus: tuple[float, ...] = (0.5, 1.0, 1.5, 2.0, 2.5, 3.0, 3.5, 4.0, 4.5, 5.0)
    lights_duration: float = 20.0
    nominal_duration: float = 30.0  # NN rollouts under perfect estimation (s)
    goal_radius: float = 0.5  # m: a rollout that comes this close to the goal reaches it
    nn_figure_time: float = 1.5  # s: the time slice of the NN bound figure (the paper's)
    exact_counterexamples: bool = True  # MPC: the table's extreme nodes (exact provenance), not corners + search
    # the reported MPC BRT solved again on grids finer by these factors (rovercore.refine; () for none):
    # its states classified safe / unsafe / unresolved; refine_band solves them on boxes around V = 0 only
    refine: tuple[float, ...] = ()
    refine_band: bool = False
    cache_dir: str | None = "runs/cache"
    seed: int = 0
    # where the units run (rovercore.parallel): "auto", "inprocess", "local" or an address
    scheduler: str = "auto"
    resume: bool = False  # reuse the finished units in the run directory
    progress: bool = True


def quick(config: RoverConfig = RoverConfig()) -> RoverConfig:
    """``config`` on a coarse grid with fewer samples and a short training (the acceptance run, ``rover --quick``)."""
    return replace(config, grid=(41, 41, 32), time_slices=26, nn_hidden=(128, 128), nn_epochs=30, mc_states=12,
                   nn_dagger_epochs=4,
                   mc_samples=100, adversarial_iterations=25, dt=0.02, lights_taus=(1.0, 2.0, 3.0, 4.0, 5.0),
                   lights_duration=10.0, exact_counterexamples=False)


@dataclass(frozen=True)
class RoverProblem:
    """What every stage of a run shares.

    Attributes:
        grid: the state grid of the value functions.
        table_grid: the MPC table's grid: ``grid`` extended on p_x and p_y by the largest error
            over the horizons plus one cell (every estimate of a state of ``grid`` lies on it).
        dynamics: the Dubins car, v = 1 m/s, |w| <= 1 rad/s.
        error: the lights-off perception error, growing as ``error_rate`` t.
        horizon: the longest horizon (s).
        control_set_times: (time_slices,) forward times (s) of the control sets, 0 .. horizon.
    """

    grid: Grid
    table_grid: Grid
    dynamics: ControlAffineDynamics
    error: GrowingBoxError
    horizon: float
    control_set_times: np.ndarray


def problem(cfg: RoverConfig) -> RoverProblem:
    """The grids, dynamics, error and times of ``cfg``."""
    grid = Grid(cfg.lo, cfg.hi, cfg.grid, periodic_dims=2)
    largest_error = np.asarray(cfg.error_rate) * max(cfg.horizons)
    margin = [int(np.ceil(largest_error[k] / grid.spacing[k] - 1e-6)) + 1 for k in range(2)]
    table_grid = Grid([cfg.lo[0] - margin[0] * grid.spacing[0], cfg.lo[1] - margin[1] * grid.spacing[1], cfg.lo[2]],
                      [cfg.hi[0] + margin[0] * grid.spacing[0], cfg.hi[1] + margin[1] * grid.spacing[1], cfg.hi[2]],
                      [cfg.grid[0] + 2 * margin[0], cfg.grid[1] + 2 * margin[1], cfg.grid[2]], periodic_dims=2)
    horizon = max(cfg.horizons)
    return RoverProblem(grid=grid, table_grid=table_grid, dynamics=dubins_car(1.0, 1.0),
                        error=GrowingBoxError(list(cfg.error_rate)), horizon=horizon,
                        control_set_times=np.linspace(0.0, horizon, cfg.time_slices))


def parallel_options(cfg: RoverConfig, out: str | None) -> dict:
    """Where the units of this run go (``rovercore.parallel``): scheduler, run directory, resume."""
    return {"scheduler": cfg.scheduler, "run_dir": out, "resume": cfg.resume}
