import os
import pathlib
import shutil
import tempfile

import pytest

from rovercore.programs import persistent_compilation_cache

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"

# One on-disk XLA cache per test session, empty at the start: a program compiled by one test
# (or the first of two runs in a cache test) is not compiled again by the next. Nothing
# carries over between sessions, so every session still compiles everything once.
_XLA_CACHE = tempfile.mkdtemp(prefix="rovercore-xla-")


def pytest_configure(config):
    os.environ["ROVERCORE_XLA_CACHE"] = _XLA_CACHE  # the CLI under test uses it too, not ~/.cache
    persistent_compilation_cache(_XLA_CACHE, max_bytes=None)


def pytest_unconfigure(config):
    shutil.rmtree(_XLA_CACHE, ignore_errors=True)


@pytest.fixture(scope="session")
def shared_dir():
    if not SHARED.is_dir():
        pytest.skip(f"shared data folder not found at {SHARED}")
    return SHARED
