"""The MPC expert as a table: its first control at every node of the table grid (cached)."""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from ... import _util
from ...controllers import TabulatedController
from .. import cache
from .config import OBSTACLES, RoverConfig, problem
from .mpc import RoverMPC

__all__ = ["mpc_table", "ExpertTable", "expert_table"]


def mpc_table(cfg: RoverConfig) -> tuple[TabulatedController, bool]:
    """(the MPC's first control (rad/s) on the table grid of ``problem(cfg)``, cache hit).

    Cached under ``cfg.cache_dir`` by a hash of the MPC's settings and the table grid."""
    table_grid = problem(cfg).table_grid
    mpc = RoverMPC(obstacles=OBSTACLES)
    key = cache.key("mpc", asdict(mpc), table_grid.describe())

    def compute():
        u, c = mpc.table(table_grid.states(np.float32).reshape(-1, 3), progress=cfg.progress)
        return {"u": u.reshape(table_grid.shape), "cost": c.reshape(table_grid.shape)}

    arrays, hit = cache.cached(cfg.cache_dir, "mpc", key, compute, lambda a, path: _util.write_npz(path, a),
                               lambda path: dict(np.load(path, allow_pickle=False)))
    return TabulatedController(table_grid, arrays["u"], name="MPC table"), hit


@dataclass(frozen=True)
class ExpertTable:
    """The MPC table stage: the controller and whether it came from the cache."""

    controller: TabulatedController
    cache_hit: bool

    def to_json(self) -> dict:
        """{"table_grid": the table grid's description, "cache": "hit" or "computed"}."""
        return {"table_grid": self.controller.grid.describe(), "cache": "hit" if self.cache_hit else "computed"}


def expert_table(cfg: RoverConfig) -> ExpertTable:
    """The MPC table of ``cfg`` (``mpc_table``) as a stage result."""
    controller, hit = mpc_table(cfg)
    return ExpertTable(controller, hit)
