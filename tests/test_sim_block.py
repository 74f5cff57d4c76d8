"""The released fleet's compiled ticks (agent.sim.kernels.released_block, issue 19).

Once every robot of a batched link-state run is released, `simulate` runs its ticks in compiled
blocks. These are only a faster way to run the same ticks: the run, its log and its events must
be the Python tick's (`simulate(..., compiled=False)`) bit for bit, whatever the noise, loss,
delay, message rate, log rate and fleet-metrics rate, and the generators must come out of a
block where tick-by-tick draws would leave them.
"""

from __future__ import annotations

import hashlib
from pathlib import Path

import numpy as np
import pytest
from fiedler.agent.config import load_config
from fiedler.agent.core import kernels as core_kernels
from fiedler.agent.core import spectrum
from fiedler.agent.sim import kernels as sim_kernels
from fiedler.agent.sim import simulator as sim

ROOT = Path(__file__).resolve().parents[1]
FIELDS = ("pose", "lambda2", "d_min", "lambda2_hat", "released", "command", "health",
          "final_pose")


class Recorded:
    """A SimLog that keeps every logged tick and event."""

    def __init__(self) -> None:
        self.blocks: list = []
        self.events: list[tuple[float, str, str, int | None]] = []
        self.order: list[str] = []

    def ticks(self, block) -> None:
        self.blocks.append({
            "t": block.t.copy(), "pose": block.pose.copy(), "true_pose": block.true_pose.copy(),
            "est": block.est.copy(), "lambda2_hat": block.lambda2_hat.copy(),
            "released": block.released.copy(), "v": block.v.copy(), "omega": block.omega.copy(),
            "lambda2": block.lambda2.copy(), "det_m": block.det_m.copy(),
            "d_min": block.d_min.copy(), "d_min_pair": block.d_min_pair.copy(),
            **{f"diag.{k}": np.asarray(a).copy() for k, a in block.diagnostics.items()},
        })
        self.order.append(f"ticks {block.t[0]:.2f}-{block.t[-1]:.2f}")

    def event(self, t: float, kind: str, message: str, robot_id: int | None = None) -> None:
        self.events.append((t, kind, message, robot_id))
        self.order.append(f"event {t:.2f} {robot_id}")

    def columns(self) -> dict[str, np.ndarray]:
        return {k: np.concatenate([b[k] for b in self.blocks]) for k in self.blocks[0]}


def _run(cfg, compiled: bool, **kw):
    log = Recorded()
    res = sim.simulate(cfg, log=log, compiled=compiled, **kw)
    return res, log


def _assert_same_run(cfg, **kw) -> sim.SimResult:
    (a, log_a), (b, log_b) = _run(cfg, True, **kw), _run(cfg, False, **kw)
    for name in FIELDS:
        np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)
    cols_a, cols_b = log_a.columns(), log_b.columns()
    assert cols_a.keys() == cols_b.keys()
    for name in cols_a:
        assert cols_a[name].dtype == cols_b[name].dtype, name
        np.testing.assert_array_equal(cols_a[name], cols_b[name], err_msg=name)
    assert log_a.events == log_b.events
    assert [o.split()[0] for o in log_a.order if o.startswith("event")] == \
        [o.split()[0] for o in log_b.order if o.startswith("event")]
    return a


@pytest.mark.parametrize("overrides", [
    {},
    {"sim": {"pose_noise_m": 0.002, "pose_noise_rad": 0.01}},
    {"sim": {"delay_ticks": 3, "loss_probability": 0.3, "pose_noise_m": 0.01}},
    {"state_every": 1, "sim": {"log_every": 3, "loss_probability": 0.2}},
], ids=["quiet", "noise", "delay-loss-noise", "rates"])
def test_compiled_ticks_are_the_python_ticks_bit_for_bit(overrides) -> None:
    cfg = load_config(ROOT / "configs" / "formation.yaml").with_overrides(
        "block", duration_s=4.0, **overrides)
    res = _assert_same_run(cfg)
    assert res.released[-1].all()


def test_a_fleet_metrics_rate_keeps_its_gaps() -> None:
    cfg = load_config(ROOT / "configs" / "formation.yaml").with_overrides("block", duration_s=3.0)
    res = _assert_same_run(cfg, fleet_every=7)
    assert np.isnan(res.lambda2[1::7]).all() and np.isfinite(res.lambda2[::7]).all()


def test_health_events_inside_a_block_come_in_time_order() -> None:
    """Two robots drive apart after release: the split flags each estimate (an event each)
    while the fleet runs in compiled blocks, and the log keeps ticks and events in order."""
    cfg = load_config(ROOT / "tests" / "configs" / "verdict_split.yaml")
    a = _assert_same_run(cfg)
    _, log = _run(cfg, True)
    released_at = int(np.argmax(a.released.all(axis=1)))
    assert released_at > 0
    assert any("disconnected" in msg and t > released_at * cfg.dt for t, _, msg, _ in log.events)
    times = [float(o.split()[1].split("-")[0]) for o in log.order]
    assert times == sorted(times)


def test_the_generators_leave_a_block_where_tick_by_tick_draws_leave_them() -> None:
    """A block's draws are taken at once; the run continues from the same generator states
    as a tick-by-tick run would (a Python tick after a block draws what it would have)."""
    cfg = load_config(ROOT / "configs" / "formation.yaml").with_overrides(
        "block", duration_s=2.0, sim={"pose_noise_m": 0.003, "loss_probability": 0.25})
    n = len(cfg.robot_ids)
    block = sim._ReleasedBlock(cfg=cfg, p=None, ids=cfg.robot_ids, reach2=0.0, max_age=1,
                               with_det=False, ka=np.zeros(14), metrics=np.zeros(5),
                               draws=(2 * n, 0), fleet_every=1,
                               law_cache=core_kernels.NO_LAW_CACHE)
    a = np.random.default_rng([cfg.seed, sim.MOCAP_STREAM])
    b = np.random.default_rng([cfg.seed, sim.MOCAP_STREAM])
    x = np.zeros((n, 3))
    ticks = [sim._measure(x, cfg.sim.pose_noise_m, 0.0, a) for _ in range(37)]
    noise = block._noise(b, 37, n)
    np.testing.assert_array_equal(np.stack(ticks), noise)
    assert a.random() == b.random()


def test_a_compiled_block_is_keyed_on_the_kernels_it_calls() -> None:
    """numba keys a cached kernel on its own file; released_block compiles the core's λ2 and
    law in, so its cache must go stale when those files change."""
    for kernel in (sim_kernels.released_block, sim_kernels.released_block_tracked):
        stamp = kernel._cache._cache_file._source_stamp
        for module in (core_kernels, spectrum):
            digest = hashlib.sha256(Path(module.__file__).read_bytes()).digest()
            assert digest in stamp[1:], module.__name__


@pytest.mark.parametrize("name", ["formation.yaml", "table_v1_exp1.yaml"])
def test_warming_the_blocks_compiles_the_types_a_run_uses(name) -> None:
    """sweep's warm-up (simulator.warm_blocks) must compile the block for the argument types
    of a real run, or every worker of a sweep compiles it again."""
    cfg = load_config(ROOT / "configs" / name)
    sim.warm_blocks(cfg, tracked=True)
    before = (len(sim_kernels.released_block.signatures),
              len(sim_kernels.released_block_tracked.signatures))
    assert before[0] >= 1 and before[1] >= 1
    res = sim.simulate(cfg.with_overrides("short", release={"hold_s": 0.2}), n_ticks=60,
                       log=Recorded())
    assert res.released[-1].all()
    assert (len(sim_kernels.released_block.signatures),
            len(sim_kernels.released_block_tracked.signatures)) == before
