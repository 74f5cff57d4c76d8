"""agent/runtime/jit_cache.py: `fiedler run` skips its warm-up only when the numba cache is known
to hold this code's kernels for this config, on this machine."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import pytest
from fiedler.agent.runtime import jit_cache


@pytest.fixture
def cache(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty numba cache directory and a private copy of the core's sources."""
    d = tmp_path / "numba"
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(d))
    core = tmp_path / "core"
    shutil.copytree(jit_cache._CORE, core,
                    ignore=shutil.ignore_patterns("__pycache__"))
    monkeypatch.setattr(jit_cache, "_CORE", core)
    return d


def test_warm_only_after_a_warm_up_of_the_same_config(cache: Path) -> None:
    assert not jit_cache.is_warm("cfg-a")
    jit_cache.mark_warm("cfg-a")
    assert (cache / jit_cache.MARKER_NAME).is_file()
    assert jit_cache.is_warm("cfg-a")
    assert not jit_cache.is_warm("cfg-b")  # another config may use other argument types
    jit_cache.mark_warm("cfg-b")
    assert jit_cache.is_warm("cfg-a") and jit_cache.is_warm("cfg-b")


def test_an_edited_kernel_means_not_warm(cache: Path) -> None:
    jit_cache.mark_warm("cfg")
    kernels = jit_cache._CORE / "kernels.py"
    kernels.write_text(kernels.read_text() + "\n# edited\n")
    assert not jit_cache.is_warm("cfg")


def test_another_numba_means_not_warm(cache: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    jit_cache.mark_warm("cfg")
    real = jit_cache.metadata.version
    monkeypatch.setattr(jit_cache.metadata, "version",
                        lambda d: "0.0.1" if d == "numba" else real(d))
    assert not jit_cache.is_warm("cfg")


@pytest.mark.parametrize("text", ["", "{", "[]", '{"fingerprint": 3}', '{"configs": "cfg"}'])
def test_a_damaged_marker_means_not_warm(cache: Path, text: str) -> None:
    cache.mkdir(parents=True)
    (cache / jit_cache.MARKER_NAME).write_text(text)
    assert not jit_cache.is_warm("cfg")
    jit_cache.mark_warm("cfg")  # and the next warm-up replaces it
    assert jit_cache.is_warm("cfg")


def test_the_marker_keeps_the_latest_configs(cache: Path) -> None:
    for k in range(jit_cache.MAX_KEYS + 5):
        jit_cache.mark_warm(f"cfg-{k}")
    assert jit_cache.is_warm(f"cfg-{jit_cache.MAX_KEYS + 4}")
    assert not jit_cache.is_warm("cfg-0")


def test_compiling_is_said_only_when_the_warm_up_outlasts_loading(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """A config not seen before mostly only loads the cached tick (~0.5 s): `fiedler run`
    says "compiling" only once its warm-up runs past COMPILE_NOTE_S, and never after it."""
    said: list[str] = []
    with jit_cache.said_if_slow(True, said.append, "compiling"):
        pass  # a load: over long before the note is due
    assert said == []
    monkeypatch.setattr(jit_cache, "COMPILE_NOTE_S", 0.01)
    heard = threading.Event()
    with jit_cache.said_if_slow(True, lambda line: (said.append(line), heard.set()), "compiling"):
        assert heard.wait(30.0)  # a compile: still running when the note is due
    assert said == ["compiling"]
    with jit_cache.said_if_slow(False, said.append, "compiling"):  # known warm: never said
        time.sleep(0.1)
    assert said == ["compiling"]
