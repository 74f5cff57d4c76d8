"""Where `fiedler simulate configs/formation.yaml --duration 60 --no-report` spends its time.

The phases of the command, each timed in this one process: imports, loading the compiled
kernels, the simulation with full-rate logging, reading the log back (the summary's source),
the metrics; plus the log writer's cost per message against `mcap.writer.Writer`.

    .venv/bin/python bench/simulate_phases.py [--duration 60]
"""

from __future__ import annotations

import argparse
import io
import tempfile
import time
from pathlib import Path

T_START = time.perf_counter()

from fiedler.agent.cli import main as cli  # noqa: E402,F401  (what the command imports)
from fiedler.agent.config import load_config  # noqa: E402
from fiedler.agent.log.mcap_writer import ChunkedWriter  # noqa: E402
from fiedler.agent.log.reader import read_log  # noqa: E402
from fiedler.agent.log.writer import LogWriter  # noqa: E402
from fiedler.agent.report.metrics import compute_metrics  # noqa: E402
from fiedler.agent.sim import kernels  # noqa: E402
from fiedler.agent.sim.simulator import simulate  # noqa: E402
from mcap.writer import CompressionType, Writer  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]


def per_message_us(writer, n: int = 100_000) -> float:
    """µs per add_message of a 200-byte message on 30 channels, zstd chunks of 1 MiB."""
    writer.start(profile="", library="bench")
    sid = writer.register_schema("s", "jsonschema", b"{}")
    cids = [writer.register_channel(f"/c{i}", "json", sid, {}) for i in range(30)]
    data = b"x" * 200
    t0 = time.perf_counter()
    for k in range(n):
        writer.add_message(cids[k % 30], 1000 * k, data, 1000 * k, k)
    writer.finish()
    return (time.perf_counter() - t0) / n * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--duration", type=float, default=60.0)
    args = ap.parse_args()
    t_imports = time.perf_counter() - T_START
    cfg = load_config(ROOT / "configs" / "formation.yaml").with_overrides(
        duration_s=args.duration)
    t0 = time.perf_counter()
    kernels.warm()
    t_warm = time.perf_counter() - t0
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "f.mcap"
        t0 = time.perf_counter()
        with LogWriter(out, cfg, source="simulate") as log:
            simulate(cfg, log=log)
        t_sim = time.perf_counter() - t0
        t0 = time.perf_counter()
        simulate(cfg)
        t_nolog = time.perf_counter() - t0
        t0 = time.perf_counter()
        data = read_log(out)
        t_read = time.perf_counter() - t0
        t0 = time.perf_counter()
        compute_metrics(data)
        t_metrics = time.perf_counter() - t0
        n_msg = data.message_count
    ours = per_message_us(ChunkedWriter(io.BytesIO(), chunk_size=1 << 20, compression="zstd"))
    stock = per_message_us(Writer(io.BytesIO(), compression=CompressionType.ZSTD))
    print(f"formation, {args.duration:g} s simulated, {n_msg:,} messages logged")
    print(f"  imports                      {t_imports:6.2f} s")
    print(f"  kernels (cache load)         {t_warm:6.2f} s")
    print(f"  simulate + log               {t_sim:6.2f} s  (without the log {t_nolog:.2f} s)")
    print(f"  read the log back            {t_read:6.2f} s")
    print(f"  metrics                      {t_metrics:6.2f} s")
    print(f"  log writer per message       {ours:6.2f} µs (mcap.writer.Writer {stock:.2f} µs)")


if __name__ == "__main__":
    main()
