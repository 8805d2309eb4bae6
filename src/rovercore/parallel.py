"""Units of work on Dask: sweeps, tiled NN bounds and falsification batches, resumable.

A job is a pure function ``fn(**params) -> dict of arrays`` and a list of ``Unit``s
(a file-safe name and JSON-able parameters). ``run_units`` runs them on

* ``"inprocess"``: the calling process, one after another (tiny jobs, debugging);
* ``"local"``: a ``dask.distributed.LocalCluster`` (one single-threaded worker process
  per core) that rovercore starts and closes;
* an address (``tcp://host:8786``) or ``DASK_SCHEDULER_ADDRESS``: an existing cluster
  (dask-jobqueue, dask-kubernetes, ``dask scheduler`` + ``dask worker`` by hand);
* ``"auto"`` (default): the address in ``DASK_SCHEDULER_ADDRESS`` if set, else in-process
  when fewer than ``min_cluster_units`` units are left (or the machine has one core),
  else a local cluster. Callers set ``min_cluster_units`` by the weight of a unit: a
  cluster costs a few seconds to start, a compile per worker and the transfer of the
  shared inputs, which pays off for many heavy units and not for a handful of light ones
  (docs/results/scale_out.md measures a design sweep both ways).

Whatever runs them, every unit goes through the same ``fn`` and the results are
written by the calling process, each to ``<run_dir>/units/<name>.npz`` through a
temporary name and a rename, with its parameters and the job's key inside. A rerun
with ``resume=True`` loads the finished units and computes only the missing ones; a
unit file from a different job (another key) is an error, not a silent reuse. A unit
that raises is retried ``retries`` times and then reported by name, with its
parameters and the error; the other units still finish.

Dask does the scheduling, transport and worker management; only the bookkeeping
around it (unit files, keys, resume, the report) is ours, since Dask itself keeps no
results across runs.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import os
import re
import time
import traceback
from dataclasses import dataclass, field

import numpy as np
from tqdm.auto import tqdm

__all__ = ["Unit", "UnitsResult", "UnitFailed", "run_units", "job_key", "describe_scheduler"]

_NAME = re.compile(r"^[A-Za-z0-9_.+-]{1,120}$")


@dataclass(frozen=True)
class Unit:
    """One unit of work: ``name`` (file-safe, unique in the job) and ``params`` for fn."""

    name: str
    params: dict = field(default_factory=dict)

    def __post_init__(self):
        if not _NAME.match(self.name):
            raise ValueError(f"unit name {self.name!r} must be 1-120 characters of letters, digits and _.+-")


@dataclass(frozen=True)
class UnitsResult:
    """What ``run_units`` returns.

    Attributes:
        results: unit name -> the unit's arrays (dict of numpy arrays), in the units' order.
        failed: unit name -> {"params", "error", "traceback"} for units that raised after retries.
        computed: names of the units computed in this run.
        resumed: names of the units loaded from their files (``resume=True``).
        timings: total_s, setup_s, compute_sum_s, slowest_unit_s (s) and slowest_unit.
        scheduler: what ran them ("inprocess", "local" or the scheduler's address).
    """

    results: dict
    failed: dict
    computed: tuple
    resumed: tuple
    timings: dict
    scheduler: str

    def ok(self) -> bool:
        """True when no unit failed."""
        return not self.failed

    def raise_failed(self):
        """Raise ``UnitFailed`` (naming every failed unit and its parameters) if any failed."""
        if self.failed:
            raise UnitFailed(self.failed)

    def report(self) -> dict:
        """JSON-ready counts, failures (parameters and error text) and timings."""
        return {"units": len(self.results) + len(self.failed), "computed": len(self.computed),
                "resumed": len(self.resumed), "failed": {k: {"params": _jsonable(v["params"]), "error": v["error"]}
                                                         for k, v in self.failed.items()},
                "scheduler": self.scheduler, "timings": self.timings}


class UnitFailed(RuntimeError):
    """Units failed after their retries; ``failed`` as in ``UnitsResult.failed``."""

    def __init__(self, failed: dict):
        self.failed = failed
        lines = [f"{k} (params {_jsonable(v['params'])}): {v['error']}" for k, v in failed.items()]
        super().__init__(f"{len(failed)} unit(s) failed after retries:\n  " + "\n  ".join(lines))


def _jsonable(obj):
    """Parameters as JSON (arrays as lists, other objects by their repr) for reports and keys."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {"__type__": type(obj).__name__, **_jsonable(dataclasses.asdict(obj))}
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray) or hasattr(obj, "__array__") and not isinstance(obj, (str, bytes)):
        a = np.asarray(obj)
        if a.size > 64:  # big arrays enter keys by digest
            return {"sha256": hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16],
                    "shape": list(a.shape), "dtype": str(a.dtype)}
        return a.tolist()
    if isinstance(obj, (str, int, float, bool)) or obj is None:
        return obj
    return repr(obj)


def job_key(*parts) -> str:
    """A short hash of what a job's results depend on (config, function, data digests)."""
    return hashlib.sha256(json.dumps(_jsonable(list(parts)), sort_keys=True).encode()).hexdigest()[:16]


def _unit_path(run_dir, name):
    return os.path.join(run_dir, "units", f"{name}.npz")


def _save_unit(run_dir, name, arrays: dict, meta: dict):
    path = _unit_path(run_dir, name)
    os.makedirs(os.path.dirname(path), exist_ok=True)
    bad = [k for k in arrays if k.startswith("__")]
    if bad:
        raise ValueError(f"unit {name}: result names may not start with '__': {bad}")
    tmp = path + f".tmp-{os.getpid()}.npz"
    np.savez(tmp, __meta__=np.asarray(json.dumps(meta)), **{k: np.asarray(v) for k, v in arrays.items()})
    os.replace(tmp, path)


def _load_unit(path):
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["__meta__"]))
        return {k: z[k] for k in z.files if k != "__meta__"}, meta


_SCATTER_BYTES = 1 << 20  # unit parameters larger than this are scattered, not put in the graph


def _call(fn, params, shared=None):
    """What a worker runs: fn(**shared, **params), arrays back, with the compute time."""
    t0 = time.perf_counter()
    out = fn(**(shared or {}), **params)
    if not isinstance(out, dict):
        raise TypeError(f"a unit function must return a dict of arrays, got {type(out).__name__}")
    return {k: np.asarray(v) for k, v in out.items()}, time.perf_counter() - t0


def describe_scheduler(scheduler: str | None) -> str:
    """The scheduler ``run_units`` would be asked for: ``DASK_SCHEDULER_ADDRESS`` when
    ``scheduler`` is "auto" (or None) and the variable is set, else ``scheduler`` itself."""
    s = "auto" if scheduler is None else scheduler
    if s == "auto" and os.environ.get("DASK_SCHEDULER_ADDRESS"):
        return os.environ["DASK_SCHEDULER_ADDRESS"]
    return s


def _client(scheduler, n_workers):
    # deferred: dask.distributed takes seconds to import and only cluster runs need it
    from dask.distributed import Client, LocalCluster

    # distributed logs every connection at INFO in this process; keep the terminal for our progress
    logging.getLogger("distributed").setLevel(logging.WARNING)

    if scheduler == "local":
        # loopback only, no dashboards (nothing to open, no port clashes between runs)
        cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1, processes=True, host="127.0.0.1",
                               dashboard_address=None, worker_dashboard_address=None,
                               scheduler_kwargs={"dashboard": False}, silence_logs=40)
        return Client(cluster), cluster
    return Client(scheduler), None


def run_units(fn, units, run_dir: str | None = None, *, key: str = "", shared: dict | None = None,
              scheduler: str | None = "auto",
              resume: bool = False, retries: int = 1, n_workers: int | None = None, min_cluster_units: int = 4,
              progress: bool = True, desc: str = "units") -> UnitsResult:
    """Run ``fn(**unit.params)`` for every unit; see the module docstring.

    Args:
        fn: a module-level function (workers import it), params -> dict of arrays.
        units: sequence of Unit with distinct names.
        run_dir: where unit files go (None: keep results in memory only, no resume).
        key: the job's key (``job_key(...)``); stored in each unit file and checked on resume.
            It must cover ``shared`` (which is not part of the units' parameters).
        shared: keyword arguments common to all units (a controller, a control set); sent
            to each worker once (Dask scatter, broadcast) instead of with every unit.
        scheduler: "auto", "inprocess", "local" or a scheduler address.
        resume: load finished units from run_dir instead of recomputing them.
        retries: extra tries of a unit that raised.
        n_workers: local cluster size (default: the number of cores).

    Returns:
        UnitsResult (failed units do not raise; call ``raise_failed()`` to make them).
    """
    units = list(units)
    names = [u.name for u in units]
    if len(set(names)) != len(names):
        dup = sorted({n for n in names if names.count(n) > 1})
        raise ValueError(f"unit names must be unique, repeated: {dup}")
    if retries < 0:
        raise ValueError(f"retries must be >= 0, got {retries}")
    if resume and run_dir is None:
        raise ValueError("resume needs a run directory (--out) holding the earlier units")
    t_all = time.perf_counter()
    results, failed, resumed, unit_s = {}, {}, [], {}
    if resume:
        for u in units:
            path = _unit_path(run_dir, u.name)
            if os.path.exists(path):
                arrays, meta = _load_unit(path)
                if meta.get("key") != key:
                    raise ValueError(f"{path} belongs to another job (key {meta.get('key')} != {key}): the "
                                     "configuration changed since it was written; use a new run directory "
                                     "or drop --resume")
                results[u.name] = arrays
                resumed.append(u.name)
    todo = [u for u in units if u.name not in results]

    sched = describe_scheduler(scheduler)
    if sched == "auto":
        sched = "inprocess" if len(todo) < min_cluster_units or (os.cpu_count() or 1) < 2 else "local"
    if sched not in ("inprocess", "local") and "://" not in sched and ":" not in sched:
        raise ValueError(f"scheduler must be 'auto', 'inprocess', 'local' or an address like tcp://host:8786, "
                         f"got {scheduler!r}")

    def finish(u, arrays, seconds, worker):
        unit_s[u.name] = seconds
        if run_dir is not None:
            _save_unit(run_dir, u.name, arrays, {"key": key, "params": _jsonable(u.params), "seconds": seconds,
                                                 "worker": worker})
        results[u.name] = arrays

    def fail(u, exc, tb):
        failed[u.name] = {"params": u.params, "error": f"{type(exc).__name__}: {exc}", "traceback": tb}

    bar = tqdm(total=len(units), initial=len(resumed), desc=desc, unit="unit", delay=1.0, leave=False,
               disable=not progress)
    t_setup = time.perf_counter()
    setup_s = 0.0
    if todo and sched == "inprocess":
        for u in todo:
            for attempt in range(retries + 1):
                try:
                    arrays, s = _call(fn, u.params, shared)
                except Exception as exc:  # noqa: BLE001 - reported by name below
                    if attempt == retries:
                        fail(u, exc, traceback.format_exc())
                    continue
                finish(u, arrays, s, "inprocess")
                break
            bar.update(1)
    elif todo:
        # deferred: dask.distributed takes seconds to import and only cluster runs need it
        from dask.distributed import as_completed

        client, cluster = _client(sched, n_workers or os.cpu_count() or 1)
        setup_s = time.perf_counter() - t_setup
        try:
            # a one-element list, so that a dict or list value is sent whole, not element-wise
            sh = {k: client.scatter([v], broadcast=True)[0] for k, v in (shared or {}).items()}
            # a unit's large arrays (e.g. per-state error signals) go as scattered data, not
            # inside the task graph (which Dask warns about and handles slowly)
            big = lambda v: isinstance(v, np.ndarray) and v.nbytes > _SCATTER_BYTES
            futs = {client.submit(_call, fn, {k: client.scatter(v) if big(v) else v for k, v in u.params.items()},
                                  sh, key=f"{desc}-{key}-{u.name}-{time.time_ns()}",
                                  retries=retries, pure=False): u for u in todo}
            for fut in as_completed(futs):
                u = futs[fut]
                try:
                    arrays, s = fut.result()
                except Exception as exc:  # noqa: BLE001 - reported by name below
                    fail(u, exc, "".join(traceback.format_exception(exc)))
                else:
                    finish(u, arrays, s, str(fut.key))
                bar.update(1)
        finally:
            client.close()
            if cluster is not None:
                cluster.close()
    bar.close()
    total = time.perf_counter() - t_all
    timings = {"total_s": total, "setup_s": setup_s, "compute_sum_s": float(sum(unit_s.values())),
               "slowest_unit_s": float(max(unit_s.values(), default=0.0)),
               "slowest_unit": max(unit_s, key=unit_s.get) if unit_s else None}
    order = {n: i for i, n in enumerate(names)}
    return UnitsResult(dict(sorted(results.items(), key=lambda kv: order[kv[0]])), failed,
                       tuple(u.name for u in todo if u.name in results), tuple(resumed), timings, sched)
