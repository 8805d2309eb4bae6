"""Falsifiers over batches of states as units of ``rovercore.parallel.run_units``
(in-process, a local Dask cluster or a remote one)."""

from __future__ import annotations

import numpy as np

from .. import parallel
from ..dynamics import check_controller_period
from .adversarial import adversarial
from .backends import choose_kernel, register_kernel
from .monte_carlo import monte_carlo
from .result import Falsification

__all__ = ["in_batches"]


def _batch_unit(method, offset, states, dynamics, controller, error, failure, horizon, options, kernel=None,
                init_errors=None, init_disturbances=None):
    """One unit of ``in_batches``: a falsifier on a batch of states (global offset). ``kernel``:
    the Monte Carlo kernel the caller chose, registered here too (a Dask worker is another
    process, where the package that registers it may not have been imported)."""
    if kernel is not None:
        register_kernel(kernel)
    fn = {"monte_carlo": monte_carlo, "adversarial": adversarial}[method]
    if init_errors is not None:
        options = {**options, "init_errors": init_errors}
    if init_disturbances is not None:
        options = {**options, "init_disturbances": init_disturbances}
    r = fn(dynamics, controller, error, failure, np.asarray(states, np.float32), horizon, index_offset=offset,
           progress=False, **options)
    return {"min_l": r.min_l, "errors": r.errors, "disturbances": r.disturbances, "method": np.asarray(r.method),
            "confirmed": r.confirmed, "replay_min_l": r.replay_min_l, "replay_margin": np.asarray(r.replay_margin),
            **{f"snap_{k}": v for k, v in r.snapshots.items()},
            **{f"snapconf_{k}": v for k, v in r.snapshot_confirmed.items()}}


def in_batches(method: str, dynamics, controller, error, failure, states, horizon: float, *,
               states_per_unit: int = 2048, scheduler: str = "auto", run_dir: str | None = None, key: str = "",
               resume: bool = False, progress: bool = True, **options) -> Falsification:
    """``monte_carlo`` or ``adversarial`` over batches of states as units of
    ``rovercore.parallel.run_units`` (in-process, a local Dask cluster or a remote one).

    The result equals one serial call on all states (the random signals are keyed by
    the global state index), replays and confirmations included. ``options`` go to the
    falsifier (samples, dt, seed, replay_margin, controller_period, ...). Unit files go to
    ``<run_dir>/units/<method>-NNNNN.npz`` when run_dir is given; unit files without the
    replay's fields (written before it existed) are refused.
    """
    if method not in ("monte_carlo", "adversarial"):
        raise ValueError(f"method must be 'monte_carlo' or 'adversarial', got {method!r}")
    if states_per_unit < 1:
        raise ValueError(f"states_per_unit must be >= 1, got {states_per_unit}")
    states = np.asarray(states, np.float32)
    if states.ndim != 2:
        raise ValueError(f"states must be (B, n), got shape {states.shape}")
    starts = range(0, len(states), states_per_unit)
    # per-state seeds are split with the states; None (not given) is dropped
    per_state = {k: v for k in ("init_errors", "init_disturbances") if (v := options.pop(k, None)) is not None}
    units = [parallel.Unit(f"{method}-{i:05d}", {"offset": int(c), "states": states[c:c + states_per_unit],
                                                 **{k: np.asarray(v[c:c + states_per_unit])
                                                    for k, v in per_state.items()}})
             for i, c in enumerate(starts)]
    shared = {"method": method, "dynamics": dynamics, "controller": controller, "error": error,
              "failure": failure, "horizon": float(horizon), "options": options}
    # a kernel backend already runs on every core: "auto" keeps its units in this process (a local
    # cluster on the same cores would only add its start-up and a compile per worker)
    kernel = choose_kernel(options.get("backend", "auto"), dynamics, controller, failure,
                           float(options.get("dt", 0.01)), error=error,
                           controller_period=options.get("controller_period")) if method == "monte_carlo" else None
    shared["kernel"] = kernel
    res = parallel.run_units(_batch_unit, units, run_dir, key=key, shared=shared, scheduler=scheduler,
                             resume=resume, progress=progress, desc=method.replace("_", " "),
                             min_cluster_units=1 << 30 if kernel is not None else 4)
    res.raise_failed()
    parts = [res.results[u.name] for u in units]
    if any("confirmed" not in p for p in parts):
        raise ValueError("unit files without the replay's confirmation (written by an older rovercore): "
                         "use a new key or run_dir")
    min_l = np.concatenate([p["min_l"] for p in parts])

    def joined(name):
        arrs = [p[name] for p in parts]
        return np.concatenate(arrs) if all(a.ndim == 3 for a in arrs) else np.empty((0,))

    snaps = {int(k[5:]): np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("snap_")}
    snapc = {int(k[9:]): np.concatenate([p[k] for p in parts]) for k in parts[0] if k.startswith("snapconf_")}
    labels = sorted({str(p["method"]) for p in parts})
    return Falsification(states, min_l, joined("errors"), " / ".join(labels), dict(sorted(snaps.items())),
                         float(options.get("dt", 0.01)), disturbances=joined("disturbances"),
                         confirmed=np.concatenate([p["confirmed"] for p in parts]),
                         replay_min_l=np.concatenate([p["replay_min_l"] for p in parts]),
                         replay_margin=float(max(float(p["replay_margin"]) for p in parts)),
                         snapshot_confirmed=dict(sorted(snapc.items())),
                         controller_period=check_controller_period(options.get("controller_period")))
