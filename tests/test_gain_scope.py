"""Issue 19: the Yang estimator's gains are checked where the Yang iteration runs, nowhere else.

A 10 × 10 grid (0.75 m apart, goals 0.3 m away) with the shipped formation's gains: link state
runs no iteration, so `fiedler config validate`, `load_config` and the checks every command
makes before it starts (`preflight`, `fleet_params`) accept it; kind yang is refused in one line
("k1/k2 = 7 must exceed the largest possible λ2 (100)"), as before. The audit (on by default)
is Yang's cross-check against the link-state view and adds no Yang to a link-state run.
"""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import yaml
from fiedler.agent.cli.common import preflight
from fiedler.agent.cli.main import main
from fiedler.agent.config import ConfigError, load_config
from fiedler.agent.params import fleet_params

FORMATION = Path(__file__).resolve().parents[1] / "configs" / "formation.yaml"


def grid(tmp_path: Path, name: str, **estimator: object) -> Path:
    data = yaml.safe_load(FORMATION.read_text())
    data["robots"] = [{"id": 10 * i + j + 1, "start": {"x": 0.75 * i, "y": 0.75 * j},
                       "goal": [0.75 * i + 0.3, 0.75 * j]} for i in range(10) for j in range(10)]
    if estimator:
        data["estimator"] = estimator
        data["state_every"] = 1  # Yang needs every state: the config refuses 2 for it
    path = tmp_path / name
    path.write_text(yaml.safe_dump(data))
    return path


def validate(monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str],
             path: Path) -> tuple[int, str, str]:
    monkeypatch.setattr(sys, "argv", ["fiedler", "config", "validate", str(path)])
    with pytest.raises(SystemExit) as exc:
        main()
    out, err = capsys.readouterr()
    return int(exc.value.code or 0), out, err


def test_a_hundred_link_state_robots_pass_every_check(tmp_path, monkeypatch, capsys) -> None:
    path = grid(tmp_path, "grid.yaml")
    cfg = load_config(path)
    assert len(cfg.robots) == 100 and cfg.estimator.kind == "linkstate" and cfg.estimator.audit
    preflight(cfg, path)
    assert len(fleet_params(cfg).robot_ids) == 100
    code, out, err = validate(monkeypatch, capsys, path)
    assert code == 0, err
    assert "ok (formation: 100 robots" in out


def test_the_same_grid_with_yang_is_refused_in_one_line(tmp_path, monkeypatch, capsys) -> None:
    path = grid(tmp_path, "yang.yaml", kind="yang")
    load_config(path)  # the file itself is well formed: the gains bind the iteration
    with pytest.raises(ConfigError, match="k1/k2 = 7 must exceed the largest possible λ2"):
        preflight(load_config(path), path)
    code, _, err = validate(monkeypatch, capsys, path)
    lines = [ln for ln in err.splitlines() if ln.strip()]
    assert code == 2 and len(lines) == 1, err
    assert lines[0].startswith("error: ") and "yang.yaml" in lines[0]
    assert "k1/k2 = 7 must exceed the largest possible λ2 (100)" in lines[0]
