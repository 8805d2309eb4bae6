"""Run-directory helpers shared by the case studies: content-keyed caches of expensive
artefacts (MPC tables, trained nets) and atomic writes of JSON and figures."""

from __future__ import annotations

import contextlib
import json
import os
import time

import numpy as np

__all__ = ["key", "cached", "save_npz", "save_json", "save_figure", "stage", "record"]


def record(timings: dict, name: str, t0: float, echo: bool = False) -> None:
    """``timings[name + "_s"]`` = seconds since ``t0``; with ``echo`` also a line on stderr
    (the stage's time as it finishes, not only in the final summary)."""
    timings[name + "_s"] = time.perf_counter() - t0
    if echo:
        import sys

        print(f"  {name.replace('_', ' ')}: {timings[name + '_s']:.1f} s", file=sys.stderr, flush=True)


@contextlib.contextmanager
def stage(timings: dict, name: str, echo: bool = False):
    """Time a stage of a run into ``timings[name + "_s"]`` (seconds); see ``record``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        record(timings, name, t0, echo)


def key(*parts) -> str:
    """A short hash of everything an artefact depends on."""
    from ..parallel import job_key

    return job_key(*parts)  # one hashing rule for caches and unit files (arrays by digest)


def cached(cache_dir: str | None, name: str, k: str, compute, save, load):
    """(object, hit): load ``<cache_dir>/<name>-<k>.npz`` if present, else compute and save it.
    A file that ``load`` refuses as stale (``StaleControlSet``: written in an older format) is
    recomputed and overwritten, never reused."""
    from ..bounds.control_set import StaleControlSet

    if cache_dir is None:
        return compute(), False
    os.makedirs(cache_dir, exist_ok=True)
    path = os.path.join(cache_dir, f"{name}-{k}.npz")
    if os.path.exists(path):
        try:
            return load(path), True
        except StaleControlSet:
            pass
    obj = compute()
    save(obj, path)
    return obj, False


def save_npz(arrays: dict, path: str) -> str:
    tmp = path + ".tmp.npz"
    np.savez(tmp, **arrays)
    os.replace(tmp, path)
    return path


def save_json(obj, path: str) -> str:
    tmp = path + ".tmp"
    with open(tmp, "w") as fh:
        json.dump(obj, fh, indent=1, default=str)
    os.replace(tmp, path)
    return path


def save_figure(fig, path: str, dpi: int = 110) -> str:
    import matplotlib.pyplot as plt

    fig.savefig(path + ".tmp.png", dpi=dpi, bbox_inches="tight")
    os.replace(path + ".tmp.png", path)
    plt.close(fig)
    return path
