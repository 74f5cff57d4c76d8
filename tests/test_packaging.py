"""Issue 11: the distribution installs ONE import package, `fiedler`, ships the example configs
and runs from an empty directory outside the repository.

A wheel is built once per session from a copy of the repository's files (so no build/ folder
lands in the checkout), without build isolation and without an index (setuptools comes from the
test extra), and installed with --no-deps into a fresh venv that borrows this venv's
dependencies through a .pth line (so no network is needed). The installed `fiedler` is then run
from a temporary directory that holds nothing.
"""

from __future__ import annotations

import os
import shutil
import site
import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
pytestmark = pytest.mark.slow


def _repo_files() -> list[str]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"],
                         cwd=REPO, capture_output=True, text=True, check=True).stdout
    return [f for f in out.splitlines() if (REPO / f).is_file()]


@pytest.fixture(scope="session")
def wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    src = tmp_path_factory.mktemp("src")
    for f in _repo_files():
        (src / f).parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(REPO / f, src / f)
    dist = tmp_path_factory.mktemp("dist")
    subprocess.run([sys.executable, "-m", "pip", "wheel", "--no-deps", "--no-build-isolation",
                    "--no-index", "-q", "-w", str(dist), str(src)], check=True, timeout=300,
                   capture_output=True)
    (whl,) = dist.glob("fiedler-*.whl")
    return whl


@pytest.fixture(scope="session")
def venv(wheel: Path, tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("venv")
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(root)], check=True,
                   timeout=120)
    purelib = subprocess.run([str(root / "bin" / "python"), "-c",
                              "import sysconfig; print(sysconfig.get_path('purelib'))"],
                             capture_output=True, text=True, check=True).stdout.strip()
    # the dependencies (numpy, zenoh, ...) of this venv, after the new venv's own packages;
    # a plain path line does not run this venv's .pth files, so its editable fiedler stays out
    deps = [p for p in site.getsitepackages() if Path(p).is_dir()]
    Path(purelib, "zz_fiedler_test_deps.pth").write_text("\n".join(deps) + "\n")
    subprocess.run([sys.executable, "-m", "pip", "--python", str(root / "bin" / "python"),
                    "install", "--no-deps", "--no-index", "-q", str(wheel)], check=True,
                   timeout=300, capture_output=True)
    return root


def test_wheel_has_one_top_level_package_and_carries_the_configs(wheel: Path) -> None:
    with zipfile.ZipFile(wheel) as z:
        names = z.namelist()
        (top,) = [n for n in names if n.endswith(".dist-info/top_level.txt")]
        assert z.read(top).decode().split() == ["fiedler"]
    tops = {n.split("/", 1)[0] for n in names}
    assert {t for t in tops if not t.endswith(".dist-info")} == {"fiedler"}
    shipped = {Path(n).name for n in names if n.startswith("fiedler/configs/")}
    assert {p.name for p in (REPO / "configs").glob("*.yaml")} <= shipped
    assert any(n.endswith(".dist-info/licenses/LICENSE") for n in names)
    assert "fiedler/agent/core/tick.py" in names  # the pure core, apart from the shells


def test_installed_fiedler_simulates_a_shipped_config_from_an_empty_directory(
        venv: Path, tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "VIRTUAL_ENV")}
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c",
         "import fiedler.agent.cli.main as c, fiedler.configs as k; print(c.__file__); "
         "print(k.__file__)"],
        cwd=empty, env=env, capture_output=True, text=True, check=True).stdout.split()
    assert all(Path(w).is_relative_to(venv) for w in where), where  # not the checkout
    fiedler = str(venv / "bin" / "fiedler")
    listed = subprocess.run([fiedler, "config", "list"], cwd=empty, env=env,
                            capture_output=True, text=True, timeout=120)
    assert listed.returncode == 0 and "formation" in listed.stdout, listed.stderr
    # section3_logdet: no release hold, so 2 s are a clean result (a 2 s formation run ends
    # before its 9 s hold and fails `released`)
    proc = subprocess.run([fiedler, "simulate", "section3_logdet", "--duration", "2"],
                          cwd=empty, env=env, capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert (empty / "out" / "section3_logdet.mcap").stat().st_size > 0
    assert (empty / "out" / "section3_logdet_report" / "metrics.json").is_file()
    version = subprocess.run([fiedler, "--version"], cwd=empty, env=env, capture_output=True,
                             text=True, timeout=60)
    assert version.returncode == 0 and version.stdout.startswith("fiedler 0.")
