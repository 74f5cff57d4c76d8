"""Where numba caches the compiled kernels, and whether that cache is already complete.

No numba import here: `fiedler run` asks `is_warm()` before it spawns the agents, and a fresh
interpreter importing numba and loading every kernel costs 1.3 s on the run's critical path
(measured on the 2-core machine with the children importing beside it). The marker is written
after a successful warm-up and names everything the compiled code depends on, so an edited
kernel, another numba or Python, or another CPU means "not warm" and the run compiles once
before any agent starts, as before (numba #4807: processes compiling one cache at once race).

numba keys its cache on the source file's path, and checks the file's modification time and
size against the index (numba/core/caching.py, `_CacheLocator` and `_index_name`): a second
checkout of the same revision has the same sources but none of the cache. So the fingerprint
names the core's directory and each file's mtime and size, not only its bytes.

This is a shell: it reads files and the environment. The core's kernels only say `cache=True`;
`use_project_cache()` points numba at the project's directory, and the CLI calls it before
anything imports numba.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import platform
import sys
import threading
from collections.abc import Callable, Iterator
from importlib import metadata
from pathlib import Path

CACHE_DIR = Path(
    os.environ.get("FIEDLER_NUMBA_CACHE_DIR")
    or Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "fiedler" / "numba"
)
MARKER_NAME = "fiedler-warm.json"
_CORE = Path(__file__).resolve().parents[1] / "core"  # the kernels and every caller's types
_SIM_KERNELS = _CORE.parent / "sim" / "kernels.py"  # the simulator's, compiled with the core's


def use_project_cache() -> None:
    """Point numba's cache at ~/.cache/fiedler/numba unless the user chose NUMBA_CACHE_DIR; must
    run before numba is imported (numba reads it once, at import)."""
    os.environ.setdefault("NUMBA_CACHE_DIR", str(CACHE_DIR))


def numba_cache_dir() -> Path:
    """The directory numba writes to (NUMBA_CACHE_DIR wins over the project's default)."""
    return Path(os.environ.get("NUMBA_CACHE_DIR") or CACHE_DIR)


def _cpu() -> str:
    """The CPU model and feature flags (numba keys its cache on LLVM's view of the same)."""
    try:
        text = Path("/proc/cpuinfo").read_text(encoding="utf-8", errors="replace")
    except OSError:
        return f"{platform.machine()} {platform.processor()}"
    keep = [line for line in text.splitlines()
            if line.split(":")[0].strip() in ("model name", "flags", "Features", "CPU part")]
    return "\n".join(sorted(set(keep)))


def fingerprint() -> str:
    """A hash of what the cached machine code depends on: the core's sources where they lie
    (path, mtime, size and bytes), numba, llvmlite, numpy, Python and the CPU."""
    h = hashlib.sha256()
    for part in (sys.version, platform.machine(), _cpu()):
        h.update(part.encode())
    for dist in ("numba", "llvmlite", "numpy"):
        try:
            h.update(f"{dist}={metadata.version(dist)}".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{dist}=?".encode())
    h.update(str(_CORE).encode())
    for src in [*sorted(_CORE.glob("*.py")), _SIM_KERNELS]:
        st = src.stat()
        h.update(f"{src.name} {st.st_mtime_ns} {st.st_size}".encode())
        h.update(src.read_bytes())
    return h.hexdigest()


def is_warm(key: str) -> bool:
    """The cache holds everything the warm-up for `key` (a digest of the experiment config,
    whose options choose which kernels and argument types the tick uses) compiles, for this
    code on this machine."""
    return key in _warmed(fingerprint())


def mark_warm(key: str) -> None:
    """Record that the warm-up for `key` just completed (atomic: no reader sees half a file)."""
    fp = fingerprint()
    keys = [*[k for k in _warmed(fp) if k != key][-(MAX_KEYS - 1):], key]
    d = numba_cache_dir()
    try:
        d.mkdir(parents=True, exist_ok=True)
        tmp = d / f".{MARKER_NAME}.{os.getpid()}"
        tmp.write_text(json.dumps({"fingerprint": fp, "configs": keys}), encoding="utf-8")
        os.replace(tmp, d / MARKER_NAME)
    except OSError:
        pass  # a read-only cache only costs the next run its warm-up


MAX_KEYS = 64


def _warmed(fp: str) -> list[str]:
    try:
        data = json.loads((numba_cache_dir() / MARKER_NAME).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return []
    if not isinstance(data, dict) or data.get("fingerprint") != fp:
        return []
    keys = data.get("configs")
    return [k for k in keys if isinstance(k, str)] if isinstance(keys, list) else []


COMPILE_NOTE_S = 2.0  # [s] a warm-up still running this long compiles; loading takes ~0.5 s


@contextlib.contextmanager
def said_if_slow(maybe: bool, say: Callable[[str], object], line: str) -> Iterator[None]:
    """Say `line` if the block (a warm-up) is still running after COMPILE_NOTE_S, and only if
    `maybe` (the cache may lack it): a config not seen before mostly only loads the cached
    tick, so saying "compiling" up front was wrong for every new config. The timer thread is
    gone when the block ends (`fiedler run` forks its agents next)."""
    note = threading.Timer(COMPILE_NOTE_S, say, (line,))
    if maybe:
        note.start()
    try:
        yield
    finally:
        note.cancel()
        if note.ident is not None:
            note.join()
