"""Run-directory helpers shared by the case studies: content-keyed caches of expensive
artefacts (MPC tables, trained nets, control sets).

The writes themselves are ``rovercore._util``'s atomic ones; ``save_npz`` and ``save_json``
are thin wrappers over them with the (object, path) order that ``cached``'s ``save`` takes.
"""

from __future__ import annotations

import os
from typing import Any, Callable

from .. import _util
from ..bounds.control_set import StaleControlSet
from ..parallel import job_key

__all__ = ["key", "cached", "save_npz", "save_json"]


def key(*parts) -> str:
    """A 16-hex-digit hash of everything an artefact depends on (configs, numbers; arrays by
    digest): one hashing rule for caches and unit files (``parallel.job_key``)."""
    return job_key(*parts)


def cached(cache_dir: str | None, name: str, k: str, compute: Callable[[], Any],
           save: Callable[[Any, str], Any], load: Callable[[str], Any]) -> tuple[Any, bool]:
    """(object, hit): load ``<cache_dir>/<name>-<k>.npz`` if present, else compute and save it.

    ``save(obj, path)`` writes what ``load(path)`` reads; ``cache_dir=None`` always computes and
    saves nothing. A file that ``load`` refuses as stale (``StaleControlSet``: written in an older
    format) is recomputed and overwritten, never reused."""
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
    """Write ``arrays`` (name -> array) to the .npz ``path`` atomically; returns ``path``."""
    return _util.write_npz(path, arrays)


def save_json(obj, path: str) -> str:
    """Write ``obj`` as indented JSON to ``path`` atomically (``str`` for what JSON does not
    know); returns ``path``."""
    return _util.write_json(path, obj)
