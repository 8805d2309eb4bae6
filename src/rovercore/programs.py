"""Compiled programs kept per problem.

``jax.jit`` caches by function identity, and the falsifiers' and rollouts' programs are
closures built per call over the dynamics, controller and failure objects, so every call
would trace and compile again (seconds per program on a CPU, per batch of states). Here
one program is kept per (site, ids of the objects it closes over, static settings); the
objects are stored with the entry, so their ids cannot be reused by other objects while it
lives. jax has no cache keyed by closed-over objects, hence this dict.
"""

from __future__ import annotations

from typing import Callable

_PROGRAMS: dict = {}


def program(site: str, objects: tuple, settings: tuple, build: Callable[[], Callable]) -> Callable:
    """``build()`` once per (site, objects by identity, settings); the cached program after."""
    key = (site, tuple(id(o) for o in objects), settings)
    if key not in _PROGRAMS:
        _PROGRAMS[key] = (build(), objects)
    return _PROGRAMS[key][0]
