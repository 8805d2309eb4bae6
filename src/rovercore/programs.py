"""Compiled programs kept per problem.

``jax.jit`` caches by function identity, and the falsifiers' and rollouts' programs are
closures built per call over the problem's objects: the failure function l (a Python
callable, not a pytree), the dynamics (its f0, G and Gd are callables) and a controller
that need not be a pytree (a user's class), so every call would trace and compile again
(slow on a CPU, and again for every batch of states). Here one program is kept per (site,
ids of the objects it closes over, static settings); the objects are stored with the
entry, so their ids cannot be reused by other objects while it lives. jax has no cache
keyed by closed-over objects, hence this dict. A program over pytrees alone (a table's
extreme search, ``bounds.table``) takes them as arguments and needs no entry here.

``persistent_compilation_cache`` turns on jax's own on-disk cache of compiled XLA
executables (keyed by the lowered program, so it also catches programs rebuilt for new
but equal objects, and a second run of a case with the same config in a new process).
"""

from __future__ import annotations

import os
import stat
import warnings
from typing import Callable

import jax

__all__ = ["program", "default_compilation_cache_dir", "persistent_compilation_cache", "prune_cache"]

_PROGRAMS: dict = {}


def program(site: str, objects: tuple, settings: tuple, build: Callable[[], Callable]) -> Callable:
    """``build()`` once per (site, objects by identity, settings); the cached program after.

    ``objects``: what the program closes over (kept alive with it); ``settings``: hashable
    static values (shapes, step sizes, a Grid)."""
    key = (site, tuple(id(o) for o in objects), settings)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = (build(), objects)
    return _PROGRAMS[key][0]


def default_compilation_cache_dir() -> str | None:
    """Where the CLI keeps compiled programs: ``$ROVERCORE_XLA_CACHE`` ("off" for none), else
    ``$XDG_CACHE_HOME/rovercore/xla`` (``~/.cache/rovercore/xla``).

    Not under the run's ``runs/cache``: an executable in the cache is native code that jax runs,
    so it must live where only this user writes, never in a folder that travels with results.
    """
    env = os.environ.get("ROVERCORE_XLA_CACHE")
    if env is not None:
        return None if env.strip().lower() in ("", "off", "none", "0") else env
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return os.path.join(base, "rovercore", "xla")


def persistent_compilation_cache(path: str, max_bytes: int | None = 2 << 30) -> bool:
    """Keep compiled XLA executables under ``path`` and reuse them; True when enabled.

    Every program is kept, however fast it compiled: a run compiles hundreds of small
    programs, which jax's default (only those that took over 1 s) would not keep.
    ``max_bytes``: when the folder holds more, the oldest entries are deleted here, once
    (jax's own LRU bound rescans the whole folder on every write, which slows a test
    session of thousands of entries markedly); None: no bound.
    jax runs what it finds there, so a folder that someone else owns or may write to is
    refused (False, with a warning). Process-wide, and fixed by the first compilation; the
    environment carries it to processes started after this call (a local Dask cluster's
    workers), which read jax's settings from it.
    """
    os.makedirs(path, mode=0o700, exist_ok=True)
    st = os.stat(path)
    uid = os.getuid() if hasattr(os, "getuid") else st.st_uid  # no owners to compare on Windows
    if st.st_uid != uid or st.st_mode & (stat.S_IWGRP | stat.S_IWOTH):
        warnings.warn(f"not using the compilation cache {path}: it must be owned by this user and writable by "
                      f"no one else (jax runs the programs it finds there); fix with `chmod go-w {path}` or set "
                      f"ROVERCORE_XLA_CACHE to another folder (or to 'off')", stacklevel=2)
        return False
    if max_bytes is not None:
        prune_cache(path, max_bytes)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    os.environ["JAX_COMPILATION_CACHE_DIR"] = path
    os.environ["JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS"] = "0"
    return True


def prune_cache(path: str, max_bytes: int) -> int:
    """Delete the oldest files of ``path`` (by modification time) until it holds at most
    ``max_bytes``; returns how many were deleted."""
    entries = []
    for e in os.scandir(path):
        if e.is_file(follow_symlinks=False):
            s = e.stat(follow_symlinks=False)
            entries.append((s.st_mtime_ns, s.st_size, e.path))
    total = sum(size for _, size, _ in entries)
    removed = 0
    for _, size, p in sorted(entries):
        if total <= max_bytes:
            break
        try:
            os.remove(p)
        except FileNotFoundError:  # another process pruned it first
            pass
        total -= size
        removed += 1
    return removed
