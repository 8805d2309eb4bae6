"""Small utilities shared across the package: progress bars, batch padding, content
digests, atomic writes and stage timing.

Private (no public name): each is a few lines over tqdm, hashlib, numpy and os, kept in one
place so every module writes files, hashes arrays and reports progress the same way.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import sys
import time
from typing import Any, Callable, Iterator

import numpy as np
from tqdm.auto import tqdm

__all__: list[str] = []


class _NoBar:
    """What ``progress_bar`` returns when progress is off: the same two methods, doing nothing."""

    def update(self, k: int = 1) -> None:
        pass

    def close(self) -> None:
        pass


def bisect_last_true(f: Callable[[float], float], lo: float, hi: float, v_lo, v_hi,
                     done: Callable[[float, float], bool]):
    """Bisection of [lo, hi] (f(lo) > 0 >= f(hi)) until ``done(lo, hi)``: (lo, hi, f(lo), f(hi))
    with f(lo) > 0 >= f(hi) kept; ``v_lo`` / ``v_hi`` the values already known at the ends."""
    while not done(lo, hi):
        mid = 0.5 * (lo + hi)
        v_mid = f(mid)
        if v_mid > 0:
            lo, v_lo = mid, v_mid
        else:
            hi, v_hi = mid, v_mid
    return lo, hi, v_lo, v_hi


def progress_bar(total: int, enabled: bool, desc: str):
    """A tqdm bar over ``total`` steps that appears only after 2 s (short work shows none),
    or a silent stand-in when ``enabled`` is False."""
    if not enabled:
        return _NoBar()
    return tqdm(total=total, desc=desc, delay=2.0, leave=False)


def pad_indices(ids: np.ndarray, batch: int) -> np.ndarray:
    """``ids`` (at most ``batch``) with the last repeated up to length ``batch``: one compiled
    shape for every chunk of a batched program (the caller drops the repeats)."""
    pad = batch - len(ids)
    return np.concatenate([ids, np.repeat(ids[-1:], pad)]) if pad else ids


def digest(*arrays) -> str:
    """A 16-hex-digit SHA-256 of arrays' shapes and float64 values (equal numbers, equal digest)."""
    h = hashlib.sha256()
    for a in arrays:
        a = np.ascontiguousarray(np.asarray(a, np.float64))
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    return h.hexdigest()[:16]


def _temporary(path: str) -> str:
    """A name beside ``path`` that keeps its extension (numpy and matplotlib choose the format
    by it) and is unique to this process (two writers never share a temporary)."""
    root, ext = os.path.splitext(path)
    return f"{root}.tmp-{os.getpid()}{ext}"


def atomic_write(path: str, write: Callable[[str], Any]) -> str:
    """Call ``write(tmp)`` on a temporary name beside ``path``, then rename it onto ``path``:
    a reader never sees a partial file, and a failed write leaves no file behind."""
    tmp = _temporary(path)
    try:
        write(tmp)
        os.replace(tmp, path)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.remove(tmp)
        raise
    return path


def write_text(path: str, text: str) -> str:
    """Write ``text`` to ``path`` atomically (``atomic_write``)."""
    def write(tmp):
        with open(tmp, "w") as fh:
            fh.write(text)
    return atomic_write(path, write)


def write_json(path: str, obj, default: Callable | None = str) -> str:
    """Write ``obj`` as indented JSON to ``path`` atomically; ``default`` turns what JSON does
    not know into something it does."""
    return write_text(path, json.dumps(obj, indent=1, default=default))


def write_npz(path: str, arrays: dict) -> str:
    """Write ``arrays`` to the .npz ``path`` atomically (plain arrays only: read with
    ``allow_pickle=False``)."""
    return atomic_write(path, lambda tmp: np.savez(tmp, **arrays))


def write_figure(fig, path: str, dpi: int = 110) -> str:
    """Save a matplotlib figure to ``path`` atomically and close it."""
    import matplotlib.pyplot as plt  # deferred: matplotlib is heavy and only reports draw figures

    try:
        return atomic_write(path, lambda tmp: fig.savefig(tmp, dpi=dpi, bbox_inches="tight"))
    finally:
        plt.close(fig)


def record(timings: dict, name: str, t0: float, echo: bool = False) -> None:
    """``timings[name + "_s"]`` = seconds since ``t0``; with ``echo`` also a line on stderr
    (the stage's time as it finishes, not only in the final summary)."""
    timings[name + "_s"] = time.perf_counter() - t0
    if echo:
        print(f"  {name.replace('_', ' ')}: {timings[name + '_s']:.1f} s", file=sys.stderr, flush=True)


@contextlib.contextmanager
def stage(timings: dict, name: str, echo: bool = False) -> Iterator[None]:
    """Time a stage of a run into ``timings[name + "_s"]`` (seconds); see ``record``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        record(timings, name, t0, echo)
