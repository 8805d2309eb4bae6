"""The benchmarks' smooth random table on the rover's domain (shared by the table scripts)."""

from __future__ import annotations

import numpy as np

import rovercore as rc


def smooth_rover_table(n: int):
    """(grid, table grid, TabulatedController): an n^3 grid on [0, 20] x [-5, 5] x [-pi, pi)
    (theta periodic) and a smooth table in [-1, 1] on it extended by the rover's largest
    error (0.5, 0.5) plus one cell."""
    grid = rc.Grid([0, -5, -np.pi], [20, 5, np.pi], [n, n, n], periodic_dims=2)
    dx = grid.spacing
    m = np.ceil(np.array([0.5, 0.5]) / np.array(dx[:2])).astype(int) + 1
    tg = rc.Grid([grid.lo[0] - m[0] * dx[0], grid.lo[1] - m[1] * dx[1], -np.pi],
                 [grid.hi[0] + m[0] * dx[0], grid.hi[1] + m[1] * dx[1], np.pi],
                 [n + 2 * m[0], n + 2 * m[1], n], periodic_dims=2)
    S = tg.states()
    table = np.clip(np.sin(S[..., 0]) * np.cos(S[..., 1]) + 0.5 * np.sin(3 * S[..., 2]), -1, 1).astype(np.float32)
    return grid, tg, rc.TabulatedController(tg, table)
