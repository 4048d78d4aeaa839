"""Rerun recording of a runtime run: time series, a road view and a blueprint.

Per step the loop hands one ``runtime.contracts.StepRecord`` to :meth:`RerunLog.log_step`
(after the command has been sent, outside the timed work), which only writes its numbers
into a preallocated numpy buffer (a few microseconds, no Rerun call). Every
``flush_every`` steps, and at the end, the buffer goes to Rerun in one ``send_columns``
call per series, in the period's slack, so the 1 ms compute budget of a step is not spent
on logging and the recorded numbers are exactly the loop's (float64 copies of them; a
float32 command round-trips bit-exactly).

Timelines: ``step`` (the loop's step count, global over the events of a run) and
``sim_time`` (step * dt, as a duration). Entities (all scalars unless said):

    speed/follower_mps, speed/leader_mps, speed/relative_mps     m/s
    gap/spacing_m                                                m
    accel/raw_mps2 (the controller's), accel/command_mps2 (sent) m/s^2
    safety/ttc_s (capped at TTC_PLOT_CAP_S), safety/headway_s (capped at HEADWAY_PLOT_CAP_S)
    comfort/jerk_mps3                                            of the sent command
    reward/f_ttc, reward/f_headway, reward/f_jerk, reward/total  the paper's features
    supervisor/state (0 active, 1 fallback, 2 override), supervisor/events (text log)
    timing/compute_ms, timing/controller_ms, timing/period_ms    real time
    road/follower, road/leader                                   2D boxes, follower frame
    run/events                                                   text: event starts, summary

The road view is drawn in the follower's frame (its rear bumper at x = -length): the
absolute positions grow to kilometres and would leave the cars as dots.
"""

from __future__ import annotations

import shutil
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.contracts import StepRecord
from runtime.reward import reward_terms, time_headway_s, time_to_collision_s

FLUSH_TIMEOUT_S = 5.0
FLUSH_STEP_TIMEOUT_S = 0.02
"""Bound on the per-batch hand-over to the sinks (a slow viewer must not stall the loop)."""
"""Longest wait for Rerun to drain its sinks at the end of a run."""
TTC_PLOT_CAP_S = 20.0
"""TTC is +inf when the gap is not closing; the plot shows it capped here."""
HEADWAY_PLOT_CAP_S = 10.0
"""Headway is +inf for a standing follower; capped like TTC."""
CAR_LENGTH_M = 4.5
CAR_WIDTH_M = 1.8
LANE_WIDTH_M = 3.7

ENTITY_OF_FIELD: dict[str, str] = {
    "follower_speed_mps": "speed/follower_mps",
    "leader_speed_mps": "speed/leader_mps",
    "relative_speed_mps": "speed/relative_mps",
    "spacing_m": "gap/spacing_m",
    "accel_raw_mps2": "accel/raw_mps2",
    "accel_command_mps2": "accel/command_mps2",
    "jerk_mps3": "comfort/jerk_mps3",
    "state": "supervisor/state",
    "compute_ms": "timing/compute_ms",
    "controller_ms": "timing/controller_ms",
    "period_ms": "timing/period_ms",
}
"""The Rerun entity of every ``StepRecord`` field but ``step`` (a timeline)."""
RECORD_FIELDS: tuple[str, ...] = StepRecord._fields[1:]
INPUTS: tuple[str, ...] = tuple(ENTITY_OF_FIELD[f] for f in RECORD_FIELDS)
"""The series the loop hands over, in the field order of ``StepRecord``."""
DERIVED: tuple[str, ...] = (
    "safety/ttc_s",
    "safety/headway_s",
    "reward/f_ttc",
    "reward/f_headway",
    "reward/f_jerk",
    "reward/total",
)
"""Computed from the inputs at flush time, vectorised with ``runtime.reward`` (off the step path)."""
SERIES: tuple[str, ...] = INPUTS + DERIVED
COLUMN = {name: i for i, name in enumerate(INPUTS)}


def default_rrd_path(runs_dir: str | Path = "runs") -> Path:
    """runs/<UTC timestamp>.rrd"""
    return Path(runs_dir) / (time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + ".rrd")


def blueprint():
    """The viewer layout: road on top, then speeds/gap, accelerations, safety, reward, timing."""
    import rerun.blueprint as rrb

    def plot(origin: str, name: str) -> rrb.TimeSeriesView:
        return rrb.TimeSeriesView(origin=origin, name=name)

    return rrb.Blueprint(
        rrb.Vertical(
            rrb.Spatial2DView(origin="road", name="Road (follower frame)",
                              visual_bounds=rrb.VisualBounds2D(x_range=[-10.0, 80.0], y_range=[-6.0, 6.0])),
            rrb.Grid(
                plot("speed", "Speeds (m/s)"),
                plot("gap", "Gap (m)"),
                plot("accel", "Acceleration: raw vs sent (m/s^2)"),
                plot("safety", "TTC and headway (s)"),
                plot("comfort", "Jerk (m/s^3)"),
                plot("reward", "Reward features"),
                plot("supervisor", "Supervisor state"),
                plot("timing", "Step timing (ms)"),
                grid_columns=4,
            ),
            rrb.TextLogView(origin="run", name="Run log"),
            row_shares=[2, 4, 1],
        ),
        collapse_panels=True,
    )


@dataclass(frozen=True)
class RerunOptions:
    rrd_path: Path | None = None
    """Save the recording here (None: no file)."""
    spawn: bool = False
    """Start a viewer and stream to it."""
    connect_url: str | None = None
    """Stream to a running viewer at this gRPC URL (rerun+http://127.0.0.1:9876/proxy)."""
    flush_every: int = 100
    """Steps buffered before one batch goes to Rerun (10 s at 10 Hz)."""
    application_id: str = "cf_runtime"
    recording_id: str | None = None


class RerunLog:
    """One recording of one run (possibly several events, one after the other)."""

    def __init__(self, options: RerunOptions, dt_s: float = C.DT_S) -> None:
        import rerun as rr

        self._rr = rr
        self.options = options
        self.dt_s = dt_s
        self.rec = rr.RecordingStream(options.application_id, recording_id=options.recording_id)
        sinks = []
        if options.rrd_path is not None:
            Path(options.rrd_path).parent.mkdir(parents=True, exist_ok=True)
            sinks.append(rr.FileSink(str(options.rrd_path)))
        if options.spawn:
            # the viewer installed beside this interpreter (the venv's bin/), when it is not on PATH
            beside = Path(sys.executable).with_name("rerun")
            rr.spawn(connect=False, recording=self.rec,
                     executable_path=str(beside) if beside.is_file() and not shutil.which("rerun") else None)
            sinks.append(rr.GrpcSink())
        if options.connect_url:
            sinks.append(rr.GrpcSink(options.connect_url))
        if sinks:
            self.rec.set_sinks(*sinks)
        self.rec.send_blueprint(blueprint())
        self._log_static()
        n = max(1, int(options.flush_every))
        self._buf = np.full((n, len(INPUTS)), np.nan)
        self._steps = np.zeros(n, dtype=np.int64)
        self._n = 0
        self.rows_logged = 0
        self.flush_s_total = 0.0
        self._flush_each_batch = True

    def _log_static(self) -> None:
        rr = self._rr
        lanes = [[[-50.0, y], [200.0, y]] for y in (-LANE_WIDTH_M / 2, LANE_WIDTH_M / 2)]
        self.rec.log("road/lane", rr.LineStrips2D(lanes, colors=[[160, 160, 160]]), static=True)
        self.rec.log("supervisor/state", rr.SeriesLines(names="state (0 active, 1 fallback, 2 override)"),
                     static=True)
        for name in SERIES:
            if name != "supervisor/state":
                self.rec.log(name, rr.SeriesLines(names=name.split("/", 1)[1]), static=True)

    def log_step(self, record: StepRecord) -> None:
        """Buffer one step's record; a full buffer goes to Rerun."""
        self._buf[self._n] = record[1:]
        self._steps[self._n] = record.step
        self._n += 1
        if self._n == len(self._steps):
            self.flush()

    def flush(self) -> None:
        """Send the buffered rows to Rerun."""
        n = self._n
        if n == 0:
            return
        t0 = time.perf_counter()
        rr = self._rr
        steps = self._steps[:n].copy()
        times = [rr.TimeColumn("step", sequence=steps), rr.TimeColumn("sim_time", duration=steps * self.dt_s)]
        buf = self._buf[:n]
        columns = {name: buf[:, j].copy() for j, name in enumerate(INPUTS)}
        columns.update(derived_series(columns))
        for name in SERIES:
            self.rec.send_columns(name, indexes=times, columns=rr.Scalars.columns(scalars=columns[name]))
        gap = buf[:, COLUMN["gap/spacing_m"]]
        gap = np.where(np.isfinite(gap), gap, 0.0)
        half = np.tile([CAR_LENGTH_M / 2, CAR_WIDTH_M / 2], (n, 1))
        follower = np.tile([-CAR_LENGTH_M / 2, 0.0], (n, 1))
        leader = np.column_stack([gap + CAR_LENGTH_M / 2, np.zeros(n)])
        state = buf[:, COLUMN["supervisor/state"]]
        colors = np.where((state == 0)[:, None], [[40, 120, 220]], [[230, 60, 40]]).astype(np.uint8)
        self.rec.send_columns("road/follower", indexes=times,
                              columns=rr.Boxes2D.columns(centers=follower, half_sizes=half, colors=colors))
        self.rec.send_columns("road/leader", indexes=times,
                              columns=rr.Boxes2D.columns(centers=leader, half_sizes=half,
                                                         colors=np.tile([[90, 90, 90]], (n, 1)).astype(np.uint8)))
        # Hand the chunks to the sinks now, in this period's slack, instead of leaving them
        # to Rerun's batcher thread, whose timed flush would land on a later deadline and
        # delay that wake-up by ~2-3 ms (measured: jitter p99 2.5 ms with, 0.07 ms without).
        if self._flush_each_batch:
            try:
                self.rec.flush(timeout_sec=FLUSH_STEP_TIMEOUT_S)
            except Exception:  # a sink that cannot keep up (an absent viewer): leave it to the batcher
                self._flush_each_batch = False
        self.rows_logged += n
        self._n = 0
        self._buf.fill(np.nan)
        self.flush_s_total += time.perf_counter() - t0

    def text(self, step: int, entity: str, message: str, level: str = "INFO") -> None:
        """A text entry (state changes, event starts): rare, so logged directly."""
        rr = self._rr
        self.rec.set_time("step", sequence=int(step))
        self.rec.set_time("sim_time", duration=step * self.dt_s)
        self.rec.log(entity, rr.TextLog(message, level=level))

    def close(self) -> None:
        """Flush everything and finish the file (safe to call twice)."""
        if self.rec is None:
            return
        self.flush()
        try:
            # bounded: a --connect URL with no viewer behind it would otherwise block forever
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        except Exception as exc:  # rerun raises when the timeout is reached
            print(f"cf-runtime: warning: Rerun did not finish sending within {FLUSH_TIMEOUT_S:g} s ({exc}); "
                  "a viewer stream may be incomplete", file=sys.stderr)
        self.rec.disconnect()
        self.rec = None


def derived_series(columns: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """TTC, headway and the paper's reward features of logged rows (``runtime.reward``)."""
    gap = columns["gap/spacing_m"]
    speed = columns["speed/follower_mps"]
    rel = columns["speed/relative_mps"]
    jerk = columns["comfort/jerk_mps3"]
    with np.errstate(invalid="ignore"):
        ttc = time_to_collision_s(gap, rel)
        headway = time_headway_s(gap, speed)
        terms = reward_terms(gap, speed, rel, jerk)
        return {
            "safety/ttc_s": np.where(np.isnan(ttc), np.nan, np.minimum(ttc, TTC_PLOT_CAP_S)),
            "safety/headway_s": np.where(np.isnan(headway), np.nan, np.minimum(headway, HEADWAY_PLOT_CAP_S)),
            "reward/f_ttc": terms.f_ttc,
            "reward/f_headway": terms.f_headway,
            "reward/f_jerk": terms.f_jerk,
            "reward/total": terms.reward,
        }


def read_series(rrd_path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one scalar series of a saved recording, sorted by step.

    Uses Rerun's own reader (``rerun.chunk.RrdReader``), so it reads what a viewer would.
    """
    from rerun.chunk import RrdReader

    want = "/" + entity.strip("/")
    steps: list[np.ndarray] = []
    values: list[np.ndarray] = []
    for chunk in RrdReader(str(rrd_path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        path = (batch.schema.metadata or {}).get(b"rerun:entity_path", b"").decode()
        if path != want or "Scalars:scalars" not in batch.schema.names or "step" not in batch.schema.names:
            continue
        steps.append(np.asarray(batch.column("step").to_numpy(zero_copy_only=False), dtype=np.int64))
        col = batch.column("Scalars:scalars")  # list<float64> per row: one scalar each
        values.append(np.asarray(col.flatten().to_numpy(zero_copy_only=False), dtype=np.float64))
    if not steps:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    s, v = np.concatenate(steps), np.concatenate(values)
    order = np.argsort(s, kind="stable")
    return s[order], v[order]
