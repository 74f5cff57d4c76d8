"""A parameter sweep over the reference simulator, without the processes: the grid of runs it
makes (`expand`), each run's config, validated like a file, and the row of summary.csv a run's
metrics make (`summary_row`). `fiedler sweep` (agent/cli/sweep.py) runs the grid in worker
processes and writes the rows and the page.

A grid is given as axes, `--set KEY=V1,V2,…`: KEY a dotted path into the config
(`sim.delay_ticks`, `control.k_c`, `duration_s`), each value a YAML scalar. The runs are the
product of every axis and the seeds, seed-major last: run 0 is every axis at its first value
with the first seed. The seeds are the config's `seed` and the next N − 1 integers, so a sweep
with one seed and no axes is `fiedler simulate CONFIG` again.

Nothing here imports the report: the row is read from the metrics dict that
agent.report.metrics.compute_metrics makes, the verdict as `fiedler simulate` prints it.
"""

from __future__ import annotations

import difflib
import itertools
import math
import re
from dataclasses import dataclass
from typing import Any

import numpy as np
import yaml
from fiedler.agent.config import (
    ConfigError,
    ExperimentConfig,
    StrictLoader,
    parse_config,
)
from pydantic import BaseModel

PERTURB_STREAM = 3
"""rng stream of the start perturbation, beside the simulator's mocap (1) and loss (2) streams:
[seed, stream] keeps the three independent, so perturbing the start changes no noise draw."""
PERTURB_TRIES = 200
"""Draws of a perturbed start before the sweep gives up on a seed (a radius so large that the
start graph almost never stays connected is a mistake, not an experiment)."""
PERTURB_MAX_M = 100.0  # [m] the config's bound on a radius: larger is a typo
RUN_ID_CELL_CHARS = 96  # file names stay well under 255 bytes with the index and seed around

RESULT_COLUMNS = ("verdict", "release_s", "lambda2_min", "lambda2_final", "d_min_m",
                  "final_error_max_m", "wall_s", "cpu_s", "log")
"""What summary.csv holds of each run after its parameters and seed: the verdict ("clean" or
"failed: " and the failed checks, as `fiedler simulate` prints them; "error: …" when the run
raised), the latest robot's release [s], the true λ2's minimum and last value (Table V.1's
Exp 3 regulates it up to ᾱ, Exp 1 as high as avoidance allows), the closest pair [m], the
largest final distance of a robot to its goal [m], the run's wall and CPU time in its worker [s]
(simulation, log, metrics; their sum over the sweep's wall time is how many cores it kept busy)
and its MCAP (empty with --no-logs)."""


@dataclass(frozen=True)
class Axis:
    """One `--set KEY=V1,V2,…`: the key, its values and each value as written."""

    key: str
    values: tuple[Any, ...]
    texts: tuple[str, ...]

    @property
    def flag(self) -> str:
        return f"--set {self.key}={','.join(self.texts)}"


@dataclass(frozen=True)
class RunSpec:
    """One run of the grid: its place, id, the value of every axis (as written), seed and the
    validated config it runs (seed and perturbed start applied)."""

    index: int
    run_id: str
    params: dict[str, str]
    seed: int
    config: ExperimentConfig


# --------------------------------------------------------------------------- --set
def parse_set(arg: str) -> Axis:
    """`KEY=V1,V2,…` as an Axis; ConfigError naming the --set when it is not one."""
    key, eq, rest = arg.partition("=")
    key = key.strip()
    if not eq or not key:
        raise ConfigError(f"--set {arg}: expected KEY=V1,V2,… (e.g. --set sim.delay_ticks=0,3)")
    if key == "seed":
        raise ConfigError(f"--set {arg}: the seed is swept by --seeds N (the config's seed and "
                          "the next N - 1)")
    check_key(key, f"--set {arg}")
    texts = tuple(t.strip() for t in rest.split(","))
    if any(not t for t in texts):
        raise ConfigError(f"--set {arg}: an empty value; give V1,V2,… (YAML scalars)")
    if len(set(texts)) != len(texts):
        raise ConfigError(f"--set {arg}: a value is repeated")
    values = []
    for t in texts:
        try:
            v = yaml.load(t, Loader=StrictLoader)  # the config file's reading: 1e-3 is a float
        except yaml.YAMLError:
            raise ConfigError(f"--set {arg}: {t!r} is not a YAML scalar") from None
        if isinstance(v, dict | list):
            raise ConfigError(f"--set {arg}: {t!r} is a YAML {type(v).__name__}; a value is a "
                              "scalar (a number, true/false, a word)")
        values.append(v)
    return Axis(key, tuple(values), texts)


def check_key(key: str, flag: str) -> None:
    """KEY names a field of the config, through its sections; a typo gets the nearest name.

    The config refuses unknown fields too, but its message cannot say what was meant; bridge
    and mocap sections take backend keys of their own, so any key below them passes here."""
    model: type[BaseModel] | None = ExperimentConfig
    parts = key.split(".")
    for i, part in enumerate(parts):
        where = ".".join(parts[:i]) or "the config"
        if model is None:
            raise ConfigError(f"{flag}: {where} is a value, not a section with fields")
        fields = model.model_fields
        if part not in fields:
            if model.model_config.get("extra") == "allow":
                return
            near = difflib.get_close_matches(part, list(fields), n=1)
            hint = f" (did you mean {'.'.join([*parts[:i], near[0]])}?)" if near else ""
            raise ConfigError(f"{flag}: {where} has no field {part!r}{hint}")
        ann = fields[part].annotation
        model = ann if isinstance(ann, type) and issubclass(ann, BaseModel) else None
    if model is not None:
        first = next(iter(model.model_fields))
        raise ConfigError(f"{flag}: {key} is a section; set one of its fields, e.g. "
                          f"{key}.{first}")


def _assign(data: dict[str, Any], key: str, value: Any) -> None:
    """data with the field at dotted `key` set to value (the sections exist in a dump)."""
    *path, leaf = key.split(".")
    node = data
    for part in path:
        node = node.setdefault(part, {})
    node[leaf] = value


def cell_config(base: ExperimentConfig, source: str,
                assignment: list[tuple[Axis, int]]) -> ExperimentConfig:
    """base with the i-th value of each axis, validated like a file: a bad value is one
    ConfigError naming the source and every --set that made it."""
    data = base.model_dump()
    for axis, i in assignment:
        _assign(data, axis.key, axis.values[i])
    given = " ".join(f"--set {a.key}={a.texts[i]}" for a, i in assignment)
    return parse_config(data, f"{source} with {given}" if given else source)


# --------------------------------------------------------------------------- the grid
def seeds_of(cfg: ExperimentConfig, n: int) -> list[int]:
    """The config's seed and the next n − 1: one seed is the config's own run."""
    if n < 1:
        raise ConfigError(f"--seeds {n}: need at least one seed")
    return [cfg.seed + k for k in range(n)]


def run_id(index: int, params: dict[str, str], seed: int, width: int) -> str:
    """A file name that says what ran: 003_sim.delay_ticks=3_sim.loss_probability=0.2_s2."""
    cell = "_".join(f"{k}={v}" for k, v in params.items())
    cell = re.sub(r"[^A-Za-z0-9._=+-]", "-", cell)[:RUN_ID_CELL_CHARS]
    return "_".join(p for p in (f"{index:0{width}d}", cell, f"s{seed}") if p)


def expand(base: ExperimentConfig, source: str, axes: list[Axis], n_seeds: int,
           perturb_m: float | None = None) -> list[RunSpec]:
    """Every run of the grid, each config validated before any runs.

    Each value is first checked alone against the config, so its error names its own --set;
    then every combination, which catches values that only clash together (r against R)."""
    keys = [a.key for a in axes]
    if len(set(keys)) != len(keys):
        dup = next(k for k in keys if keys.count(k) > 1)
        raise ConfigError(f"--set {dup}: given twice; list every value in one --set")
    for a in axes:
        for i in range(len(a.values)):
            cell_config(base, source, [(a, i)])
    seeds = seeds_of(base, n_seeds)
    if perturb_m is not None and not (math.isfinite(perturb_m) and
                                      0.0 < perturb_m <= PERTURB_MAX_M):
        raise ConfigError(f"--perturb-start {perturb_m}: must be a distance in (0, "
                          f"{PERTURB_MAX_M:g}] m")
    cells = list(itertools.product(*(range(len(a.values)) for a in axes)))
    total = len(cells) * len(seeds)
    width = len(str(max(total - 1, 0)))
    specs: list[RunSpec] = []
    for cell in cells:
        assignment = list(zip(axes, cell, strict=True))
        cfg = cell_config(base, source, assignment)
        params = {a.key: a.texts[i] for a, i in assignment}
        for seed in seeds:
            run = cfg.with_overrides(f"{source} with --seeds", seed=seed)
            if perturb_m is not None:
                run = perturb_start(run, perturb_m, seed, source)
            idx = len(specs)
            specs.append(RunSpec(idx, run_id(idx, params, seed, width), params, seed, run))
    return specs


def perturb_start(cfg: ExperimentConfig, radius_m: float, seed: int,
                  source: str) -> ExperimentConfig:
    """cfg with every robot's start position moved by up to radius_m, uniform on the disc,
    drawn from the seed; draws the config refuses (the start graph split, two robots within r)
    are drawn again. The draws depend on the seed alone, so the cells of one seed start alike
    wherever every cell accepts the same draw."""
    rng = np.random.default_rng([seed, PERTURB_STREAM])
    robots = cfg.model_dump()["robots"]
    last = ""
    for _ in range(PERTURB_TRIES):
        r = radius_m * np.sqrt(rng.random(len(robots)))
        a = 2.0 * np.pi * rng.random(len(robots))
        moved = [{**rb, "start": {**rb["start"], "x": rb["start"]["x"] + float(r[k] * np.cos(a[k])),
                                  "y": rb["start"]["y"] + float(r[k] * np.sin(a[k]))}}
                 for k, rb in enumerate(robots)]
        try:
            return cfg.with_overrides(f"{source} with --perturb-start {radius_m:g}",
                                      robots=moved)
        except ConfigError as err:
            last = str(err)
    raise ConfigError(f"--perturb-start {radius_m:g}: none of {PERTURB_TRIES} draws for seed "
                      f"{seed} kept the start valid; the last: {last}")


# --------------------------------------------------------------------------- rows
def columns(axes: list[Axis], perturbed: bool) -> list[str]:
    """summary.csv's header: run, the axes' keys, seed, [perturb_start_m], RESULT_COLUMNS."""
    return ["run", *(a.key for a in axes), "seed",
            *(["perturb_start_m"] if perturbed else []), *RESULT_COLUMNS]


def verdict_text(metrics: dict[str, Any]) -> str:
    """"clean", or "failed: " and the checks `fiedler simulate` names when it exits 1."""
    failed = metrics.get("verdict", {}).get("failed", [])
    return "clean" if not failed else "failed: " + ", ".join(failed)


def latest_release(metrics: dict[str, Any], cfg: ExperimentConfig) -> float | None:
    """[s] when the last robot was released; None when one with a goal never was (the
    verdict's `released`) or none was. Robots without a goal count too: in Table V.1's Exp 1
    and Exp 3 nobody has one, and every robot moves once released."""
    releases = metrics.get("release_s", {})
    movers = cfg.mover_ids
    times = [t for t in releases.values() if t is not None]
    if not times or any(releases.get(str(rid)) is None for rid in movers):
        return None
    return float(max(times))


def _base_row(spec: RunSpec, perturb_m: float | None) -> dict[str, Any]:
    row: dict[str, Any] = {"run": spec.run_id, **spec.params, "seed": spec.seed}
    if perturb_m is not None:
        row["perturb_start_m"] = perturb_m
    return row


def summary_row(spec: RunSpec, metrics: dict[str, Any], wall_s: float, cpu_s: float,
                log: str, perturb_m: float | None = None) -> dict[str, Any]:
    """A run's row of summary.csv from its metrics (agent.report.metrics.compute_metrics)."""
    return {
        **_base_row(spec, perturb_m),
        "verdict": verdict_text(metrics),
        "release_s": latest_release(metrics, spec.config),
        "lambda2_min": metrics.get("lambda2", {}).get("min"),
        "lambda2_final": metrics.get("lambda2", {}).get("final"),
        "d_min_m": metrics.get("d_min", {}).get("min_m"),
        "final_error_max_m": metrics.get("formation", {}).get("max_final_error_m"),
        "wall_s": round(wall_s, 3),
        "cpu_s": round(cpu_s, 3),
        "log": log,
    }


def error_row(spec: RunSpec, message: str, perturb_m: float | None = None) -> dict[str, Any]:
    """The row of a run that raised instead of finishing: it fails the sweep too."""
    row = {**_base_row(spec, perturb_m), **dict.fromkeys(RESULT_COLUMNS)}
    row["verdict"] = "error: " + " ".join(message.split())
    row["log"] = ""
    return row


def row_failed(row: dict[str, Any]) -> bool:
    return row.get("verdict") != "clean"
