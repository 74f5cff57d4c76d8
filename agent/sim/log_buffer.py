"""The simulator's log: the fleet's logged ticks buffered in arrays, written a block at a time.

`simulate` hands each tick (or a compiled block of ticks) to `LogBuffer`, which keeps the rows
`LogWriter.ticks` encodes and writes each estimate-health change as an `/events` entry after
its tick's row, so the file stays in time order.
"""

from __future__ import annotations

from dataclasses import fields
from typing import TYPE_CHECKING

import numpy as np
import numpy.typing as npt
from fiedler.agent.core.tick import (
    Diagnostics,
    FleetDiagnostics,
    health_event,
    packed_diagnostics,
)
from fiedler.agent.log.writer import TickBlock

if TYPE_CHECKING:
    from fiedler.agent.sim.simulator import FleetMetrics, SimLog, _Series, _TickResult

FloatArray = npt.NDArray[np.float64]


LOG_BLOCK_TICKS = 100  # logged ticks encoded per LogWriter.ticks call


class LogBuffer:
    """The logged ticks of the fleet, kept in arrays and written a block at a time."""

    def __init__(self, log: SimLog, ids: list[int], n_logged: int) -> None:
        self.log, self.ids = log, ids
        b, n = max(1, min(LOG_BLOCK_TICKS, n_logged)), len(ids)
        self.size, self.used = b, 0
        self.t = np.zeros(b)
        self.pose, self.true_pose = np.zeros((b, n, 3)), np.zeros((b, n, 3))
        self.est = np.zeros((b, n, 5))
        self.lam_hat, self.released = np.zeros((b, n)), np.zeros((b, n), dtype=bool)
        self.v, self.omega = np.zeros((b, n)), np.zeros((b, n))
        self.fleet = np.zeros((b, 3))  # λ2, det M, d_min
        self.pair = np.zeros((b, 2), dtype=np.int64)
        self.diag: dict[str, npt.NDArray] = {}

    def add(self, t: float, x: FloatArray, measured: FloatArray, est: FloatArray,
            lam_hat: FloatArray, released: npt.NDArray[np.bool_], v: FloatArray,
            omega: FloatArray, diag: dict[str, npt.NDArray], metrics: FleetMetrics) -> None:
        i = self.used
        self.t[i] = t
        self.pose[i], self.true_pose[i], self.est[i] = measured, x, est
        self.lam_hat[i], self.released[i], self.v[i], self.omega[i] = lam_hat, released, v, omega
        self.fleet[i] = metrics.lambda2, metrics.det_m, metrics.d_min
        self.pair[i] = metrics.d_min_pair
        for name, col in diag.items():
            if name not in self.diag:
                self.diag[name] = np.zeros((self.size, *np.shape(col)), dtype=np.asarray(col).dtype)
            self.diag[name][i] = col
        self.used = i + 1
        if self.used == self.size:
            self.flush()

    def block(self, start: int, done: int, dt: float, log_every: int, series: _Series,
              meas: FloatArray, cmd: FloatArray, packed: FloatArray, fleet: FloatArray,
              pair: npt.NDArray[np.int64]) -> None:
        """`tick` for the `done` ticks of a released block from `start` (rows of its buffers),
        the logged ones copied a run at a time, each health event after its tick's row."""
        steps = np.arange(start, start + done)
        t = steps * dt
        health = series.health[start:start + done]
        before = series.health[start - 1] if start > 0 else np.zeros(health.shape[1], np.int64)
        changed = np.flatnonzero((np.diff(health, axis=0, prepend=before[None]) != 0).any(1))
        lo = 0
        for hi, s in [*((int(c) + 1, int(c)) for c in changed), (done, -1)]:
            rows = np.flatnonzero(steps[lo:hi] % log_every == 0) + lo
            if rows.size:
                self._rows(rows, t, series, start, meas, cmd, packed, fleet, pair)
            if s >= 0:
                self._events(float(t[s]), health[s - 1] if s > 0 else before, health[s])
            lo = hi

    def _rows(self, rows: npt.NDArray[np.intp], t: FloatArray, series: _Series, start: int,
              meas: FloatArray, cmd: FloatArray, packed: FloatArray, fleet: FloatArray,
              pair: npt.NDArray[np.int64]) -> None:
        """Append block rows `rows` (a tick's row as `add` makes it), flushing when full."""
        lam = series.lam_hat[start + rows]
        health = series.health[start + rows]
        yes = np.ones(lam.shape, dtype=bool)
        # a released link-state fleet: released, poses usable, no estimator to reset
        diag = diag_columns(packed_diagnostics(packed[rows], lam, lam, yes, yes, ~yes,
                                               health == 0, health))
        ids = np.asarray(self.ids)
        i = 0
        while i < rows.size:
            take = min(self.size - self.used, rows.size - i)
            dst, src = slice(self.used, self.used + take), slice(i, i + take)
            r = rows[src]
            self.t[dst] = t[r]
            self.pose[dst], self.true_pose[dst] = meas[r], series.pose[start + r]
            self.est[dst] = 0.0
            self.lam_hat[dst], self.released[dst] = lam[src], True
            self.v[dst], self.omega[dst] = cmd[r, :, 0], cmd[r, :, 1]
            self.fleet[dst] = fleet[r]
            self.pair[dst] = ids[pair[r]]
            for name in DIAG_FIELDS:
                col = diag[name]
                if name not in self.diag:
                    self.diag[name] = np.zeros((self.size, *col.shape[1:]), dtype=col.dtype)
                self.diag[name][dst] = col[src]
            self.used += take
            i += take
            if self.used == self.size:
                self.flush()

    def tick(self, step: int, t: float, x: FloatArray, measured: FloatArray, out: _TickResult,
             metrics: FleetMetrics, health: npt.NDArray[np.int64], log_every: int) -> None:
        """Log tick `step` (every log_every-th) and each change of a robot's estimate health."""
        if step % log_every == 0:
            self.add(t, x, measured, out.est, out.lam_hat, out.released, out.v, out.omega,
                     diag_columns(out.diags), metrics)
        prev = health[step - 1] if step > 0 else np.zeros(health.shape[1], dtype=np.int64)
        self._events(t, prev, health[step])

    def _events(self, t: float, prev: npt.NDArray[np.int64],
                now: npt.NDArray[np.int64]) -> None:
        """An `/events` entry for each robot whose estimate health changed from prev to now."""
        for k in np.flatnonzero(now != prev):
            msg = health_event(int(prev[k]), int(now[k]))
            if msg is not None:
                self.flush()  # the file stays in time order
                self.log.event(t, "estimate", msg, self.ids[k])

    def flush(self) -> None:
        u = self.used
        if u == 0:
            return
        self.log.ticks(TickBlock(
            t=self.t[:u], ids=self.ids, pose=self.pose[:u], true_pose=self.true_pose[:u],
            est=self.est[:u], lambda2_hat=self.lam_hat[:u], released=self.released[:u],
            v=self.v[:u], omega=self.omega[:u],
            diagnostics={k: a[:u] for k, a in self.diag.items()},
            lambda2=self.fleet[:u, 0], det_m=self.fleet[:u, 1], d_min=self.fleet[:u, 2],
            d_min_pair=self.pair[:u]))
        self.used = 0


DIAG_FIELDS = tuple(f.name for f in fields(Diagnostics))  # the order of a message's keys


def diag_columns(diag: FleetDiagnostics | list[Diagnostics]) -> dict[str, npt.NDArray]:
    """The per-robot diagnostics of one tick as columns, in `Diagnostics` field order."""
    if isinstance(diag, list):
        return {name: np.array([getattr(d, name) for d in diag]) for name in DIAG_FIELDS}
    return {name: getattr(diag, name) for name in DIAG_FIELDS}
