"""Compiled programs kept per problem.

``jax.jit`` caches by function identity, and the falsifiers' and rollouts' programs are
closures built per call over the dynamics, controller and failure objects, so every call
would trace and compile again (seconds per program on a CPU, per batch of states). Here
one program is kept per (site, ids of the objects it closes over, static settings); the
objects are stored with the entry, so their ids cannot be reused by other objects while it
lives. jax has no cache keyed by closed-over objects, hence this dict.

``persistent_compilation_cache`` turns on jax's own on-disk cache of compiled XLA
executables (keyed by the lowered program, so it also catches programs rebuilt for new
but equal objects, e.g. a second run of a case with the same config).
"""

from __future__ import annotations

import os
from typing import Callable

_PROGRAMS: dict = {}


def program(site: str, objects: tuple, settings: tuple, build: Callable[[], Callable]) -> Callable:
    """``build()`` once per (site, objects by identity, settings); the cached program after."""
    key = (site, tuple(id(o) for o in objects), settings)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = (build(), objects)
    return _PROGRAMS[key][0]


def persistent_compilation_cache(path: str) -> None:
    """Keep every compiled XLA executable under ``path`` (created if missing) and reuse it.

    Every program is kept, however fast it compiled: on a CPU a run compiles hundreds of
    programs of 0.05-2 s each, and jax's default (only those over 1 s) would keep few.
    """
    import jax

    os.makedirs(path, exist_ok=True)
    jax.config.update("jax_compilation_cache_dir", path)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.0)
    jax.config.update("jax_persistent_cache_min_entry_size_bytes", 0)
