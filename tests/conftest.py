import os
import pathlib
import shutil
import tempfile

import pytest
from hypothesis import settings

from rovercore.programs import persistent_compilation_cache

# CI runs the property tests derandomized (the same examples every run, no example database),
# so a submission's result does not depend on the draw; locally they explore new examples
settings.register_profile("ci", derandomize=True, database=None)
if os.environ.get("CI"):
    settings.load_profile("ci")

SHARED = pathlib.Path(__file__).resolve().parents[1].parent / "shared"

# One on-disk XLA cache per test session, empty at the start: a program compiled by one test
# (or the first of two runs in a cache test) is not compiled again by the next. Nothing
# carries over between sessions, so every session still compiles everything once. Under
# pytest-xdist the controller makes the folder and its workers share it (they inherit the
# environment); only the process that made it deletes it.
_ENV = "ROVERCORE_TEST_XLA_CACHE"
_made_here = None


def pytest_configure(config):
    global _made_here
    path = os.environ.get(_ENV) if hasattr(config, "workerinput") else None
    if path is None:
        path = _made_here = tempfile.mkdtemp(prefix="rovercore-xla-")
        os.environ[_ENV] = path
    os.environ["ROVERCORE_XLA_CACHE"] = path  # the CLI under test uses it too, not ~/.cache
    persistent_compilation_cache(path, max_bytes=None)


def pytest_unconfigure(config):
    if _made_here is not None:
        shutil.rmtree(_made_here, ignore_errors=True)


@pytest.fixture(scope="session")
def shared_dir():
    if not SHARED.is_dir():
        pytest.skip(f"shared data folder not found at {SHARED}")
    return SHARED
