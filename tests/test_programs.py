"""The on-disk compilation cache: where it lives, what it refuses, that it is really used."""

import os
import stat
import warnings

import jax
import jax.numpy as jnp
import pytest

from rovercore import programs


def test_default_dir_follows_the_environment(monkeypatch, tmp_path):
    monkeypatch.delenv("ROVERCORE_XLA_CACHE", raising=False)
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path))
    assert programs.default_compilation_cache_dir() == os.path.join(str(tmp_path), "rovercore", "xla")
    monkeypatch.setenv("ROVERCORE_XLA_CACHE", str(tmp_path / "mine"))
    assert programs.default_compilation_cache_dir() == str(tmp_path / "mine")
    for off in ("off", "OFF", "", "none", "0"):
        monkeypatch.setenv("ROVERCORE_XLA_CACHE", off)
        assert programs.default_compilation_cache_dir() is None


def test_a_folder_others_may_write_is_refused(tmp_path):
    before = jax.config.jax_compilation_cache_dir
    d = tmp_path / "shared"
    d.mkdir()
    os.chmod(d, 0o777)
    with warnings.catch_warnings(record=True) as w:
        warnings.simplefilter("always")
        assert programs.persistent_compilation_cache(str(d)) is False
    assert any("chmod go-w" in str(x.message) for x in w)
    assert jax.config.jax_compilation_cache_dir == before  # nothing switched


_KEYS = ("jax_compilation_cache_dir", "jax_persistent_cache_min_compile_time_secs")


def test_new_folder_is_private_and_the_session_cache_is_used(tmp_path, monkeypatch):
    # a folder it creates is the user's alone, and the settings keep every program
    saved = {k: getattr(jax.config, k) for k in _KEYS}
    for k in _KEYS:  # restored after the test (monkeypatch records them now)
        monkeypatch.setenv(k.upper(), os.environ.get(k.upper(), "placeholder"))
    d = tmp_path / "new" / "xla"
    try:
        assert programs.persistent_compilation_cache(str(d)) is True
        assert stat.S_IMODE(os.stat(d).st_mode) & 0o077 == 0
        assert jax.config.jax_compilation_cache_dir == str(d)
        assert jax.config.jax_persistent_cache_min_compile_time_secs == 0.0
        # worker processes started from here (a local Dask cluster) read the same settings
        import subprocess
        import sys

        probe = "import jax; print(jax.config.jax_compilation_cache_dir, jax.config.jax_persistent_cache_min_compile_time_secs)"
        got = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, check=True).stdout.split()
        assert got == [str(d), "0.0"]
    finally:
        for k, v in saved.items():
            jax.config.update(k, v)
    # conftest turned the cache on for this session: a program compiled now is written there,
    # fast as it compiles (jax's default keeps only those over 1 s)
    path = jax.config.jax_compilation_cache_dir
    if path is None:
        pytest.skip("no session compilation cache (conftest not loaded)")

    def rovercore_cache_probe(x):
        return jnp.cos(x) * 7.25 - 0.5

    jax.jit(rovercore_cache_probe)(jnp.arange(3.0)).block_until_ready()
    assert any("rovercore_cache_probe" in f for f in os.listdir(path))


def test_prune_deletes_the_oldest_until_within_the_bound(tmp_path):
    for i, size in enumerate([300, 200, 100, 400]):
        f = tmp_path / f"e{i}-cache"
        f.write_bytes(b"x" * size)
        os.utime(f, ns=(10**18 + i * 10**9, 10**18 + i * 10**9))  # e0 oldest ... e3 newest
    assert programs.prune_cache(str(tmp_path), 1000) == 0  # exactly at the bound: kept
    assert programs.prune_cache(str(tmp_path), 600) == 2  # 1000 -> 700 (e0) -> 500 (e1)
    assert sorted(os.listdir(tmp_path)) == ["e2-cache", "e3-cache"]
    assert programs.prune_cache(str(tmp_path), 0) == 2 and os.listdir(tmp_path) == []
