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
    supervisor/state (0 active, 1 fallback, 2 override, 3 disengaged), supervisor/events (text log)
    driver/events, driver/settings, cruise/events                 text: the driver's controls, the cruise's modes
    timing/compute_ms, timing/controller_ms, timing/period_ms    real time
    road/follower, road/leader                                   2D boxes, follower frame
    run/events                                                   text: event starts, summary

The road view is drawn in the follower's frame (its rear bumper at x = -length): the
absolute positions grow to kilometres and would leave the cars as dots.

The file is written whole or not at all (:class:`RecordingFile`): Rerun's file sink writes
into a pipe, a thread copies the pipe into a temporary file beside the target
(``runtime.common.atomic.AtomicFile``), and :meth:`RerunLog.close` moves it into place only when
every byte was written and the file ends with Rerun's footer. A write error (a full disk)
is kept, the pipe is still drained so Rerun's writer never fails or blocks (a failing file
sink can leave ``disconnect`` waiting forever), and ``close`` raises :class:`RecordingError`
with the temporary file removed.
"""

from __future__ import annotations

import errno
import os
import shutil
import sys
import tempfile
import threading
import time
import warnings
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runtime import constants as C
from runtime.common.atomic import AtomicFile
from runtime.contracts import StepRecord
from runtime.scoring.reward import reward_terms, time_headway_s, time_to_collision_s

FLUSH_TIMEOUT_S = 5.0
"""Longest wait for Rerun to drain its sinks at the end of a run."""
FLUSH_STEP_TIMEOUT_S = 0.02
"""Bound on the per-batch hand-over to the sinks (a slow viewer must not stall the loop)."""
COPY_CHUNK_BYTES = 1 << 16
"""Largest read from the recording pipe at a time (a Linux pipe holds 64 KiB), into one buffer
allocated once: a run's memory stays flat."""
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
"""Computed from the inputs at flush time, vectorised with ``runtime.scoring.reward`` (off the step path)."""
SERIES: tuple[str, ...] = INPUTS + DERIVED
COLUMN = {name: i for i, name in enumerate(INPUTS)}


UNIQUE_NAME_TRIES = 1000
"""Names tried for a recording that must not replace another: ``X.rrd``, ``X-2.rrd``, ...
(a thousand runs started within one second)."""


def default_rrd_path(runs_dir: str | Path = "runs") -> Path:
    """runs/<UTC timestamp>.rrd (saved under the first free name of :func:`unique_names`)"""
    return Path(runs_dir) / (time.strftime("%Y%m%dT%H%M%SZ", time.gmtime()) + ".rrd")


def unique_names(path: Path):
    """``path``, then ``stem-2.suffix``, ``stem-3.suffix``, ... (``UNIQUE_NAME_TRIES`` in all)."""
    yield path
    for i in range(2, UNIQUE_NAME_TRIES + 1):
        yield path.with_name(f"{path.stem}-{i}{path.suffix}")


class RecordingError(OSError):
    """The recording could not be saved whole (a full disk, an I/O error); nothing was left at
    the target path."""


class RecordingFile:
    """The .rrd of one recording: a pipe for Rerun's file sink (:attr:`sink_path`), copied by a
    thread into a temporary file beside ``path``, which :meth:`commit` moves into place.

    The pipe's read end and a spare write end are opened here, before Rerun opens it: reads
    then block until the last writer is gone instead of seeing an early end of file, and
    Rerun's open never waits for a reader.
    """

    def __init__(self, path: str | Path, unique: bool = False) -> None:
        self.path = Path(path)
        self.unique = unique
        """Save under the first free name of :func:`unique_names` (exclusive creation: two runs
        that start in the same second keep both recordings) instead of replacing ``path``."""
        self._target = AtomicFile(self.path)
        self._fifo_dir = Path(tempfile.mkdtemp(prefix="cf-rrd-"))
        self.sink_path = self._fifo_dir / "recording.rrd"
        os.mkfifo(self.sink_path, 0o600)
        self._read_fd = os.open(self.sink_path, os.O_RDONLY | os.O_NONBLOCK)
        os.set_blocking(self._read_fd, True)
        self._spare_fd: int | None = os.open(self.sink_path, os.O_WRONLY)
        self._out_fd = os.open(self._target.tmp, os.O_WRONLY | os.O_TRUNC | getattr(os, "O_NOFOLLOW", 0))
        self.bytes_written = 0
        self.error: OSError | None = None
        self._thread = threading.Thread(target=self._copy, name="cf-rrd-writer", daemon=True)
        self._thread.start()

    def _copy(self) -> None:
        buffer = bytearray(COPY_CHUNK_BYTES)
        whole = memoryview(buffer)
        while True:
            try:
                n = os.readv(self._read_fd, [buffer])
            except OSError as exc:  # not seen in practice; end rather than spin
                self.error = self.error or exc
                return
            if not n:
                return
            if self.error is not None:
                continue  # keep draining, so Rerun's writer neither fails nor blocks
            view = whole[:n]
            try:
                while view:
                    n = os.write(self._out_fd, view)
                    view = view[n:]
                    self.bytes_written += n
            except OSError as exc:
                self.error = exc

    def _finish_copy(self, timeout_s: float) -> None:
        """After Rerun has closed its end: close ours, wait for the copy to reach the end."""
        if self._spare_fd is not None:
            os.close(self._spare_fd)
            self._spare_fd = None
        self._thread.join(timeout_s)
        if self._thread.is_alive() and self.error is None:
            self.error = OSError(f"the recording pipe did not reach its end within {timeout_s:g} s")

    def _close_fds(self) -> None:
        for name in ("_spare_fd", "_out_fd", "_read_fd"):
            fd = getattr(self, name)
            if fd is not None and not (name == "_read_fd" and self._thread.is_alive()):
                os.close(fd)
                setattr(self, name, None)
        shutil.rmtree(self._fifo_dir, ignore_errors=True)

    def commit(self, timeout_s: float = FLUSH_TIMEOUT_S) -> Path:
        """Move the complete file into place; RecordingError (temporary file removed) if any
        write failed or the file is not a whole recording."""
        try:
            self._finish_copy(timeout_s)
            if self.error is None:
                try:
                    os.fsync(self._out_fd)
                except OSError as exc:  # delayed write errors surface here (NFS, a full thin pool)
                    self.error = exc
            if self.error is None and not _has_footer(self._target.tmp):
                self.error = OSError("Rerun did not finish the file (no footer)")
        finally:
            self._close_fds()
        if self.error is not None:
            self._target.discard()
            reason = self.error.strerror or str(self.error)
            raise RecordingError(self.error.errno or 0, f"recording not saved: {reason}", str(self.path))
        if not self.unique:
            return self._target.commit()
        for name in unique_names(self.path):
            self._target.path = name
            try:
                self.path = self._target.commit(exclusive=True)
                return self.path
            except FileExistsError:
                continue
        self._target.discard()
        raise RecordingError(errno.EEXIST, f"recording not saved: {UNIQUE_NAME_TRIES} names taken", str(self.path))

    def discard(self) -> None:
        """Drop the recording (after Rerun has closed its end)."""
        try:
            self._finish_copy(FLUSH_TIMEOUT_S)
        finally:
            self._close_fds()
            self._target.discard()


def _has_footer(path: Path) -> bool:
    """True when Rerun's reader finds the footer that its file sink writes last."""
    from rerun.chunk import RrdReader

    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        try:
            RrdReader(str(path))
        except Exception:
            return False
    return not any("footer" in str(w.message).lower() for w in caught)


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
    unique_name: bool = False
    """Never replace a file at ``rrd_path``: save under the first free name of
    :func:`unique_names` (the default ``runs/<timestamp>.rrd`` of cf-runtime)."""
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
        n = max(1, int(options.flush_every))
        self._buf = np.full((n, len(INPUTS)), np.nan)
        self._steps = np.zeros(n, dtype=np.int64)
        self._n = 0
        self.rows_logged = 0
        self.flush_s_total = 0.0
        self._flush_each_batch = True
        self.rec = rr.RecordingStream(options.application_id, recording_id=options.recording_id)
        self.file: RecordingFile | None = None
        try:
            self._start(options)
        except BaseException:
            self.discard()  # no pipe, thread or temporary file left behind
            raise

    def _start(self, options: RerunOptions) -> None:
        rr = self._rr
        sinks = []
        if options.rrd_path is not None:
            self.file = RecordingFile(options.rrd_path, unique=options.unique_name)
            sinks.append(rr.FileSink(str(self.file.sink_path)))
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

    def _log_static(self) -> None:
        rr = self._rr
        lanes = [[[-50.0, y], [200.0, y]] for y in (-LANE_WIDTH_M / 2, LANE_WIDTH_M / 2)]
        self.rec.log("road/lane", rr.LineStrips2D(lanes, colors=[[160, 160, 160]]), static=True)
        self.rec.log("supervisor/state", rr.SeriesLines(names="state (0 active, 1 fallback, 2 override, 3 disengaged)"),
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

    def close(self) -> Path | None:
        """Flush everything, finish the file and move it into place (safe to call twice).

        Returns the recording's path (None: no file); raises :class:`RecordingError` when the
        file could not be written whole (nothing is left at the path then).
        """
        if self.rec is None:
            return self.options.rrd_path if self.file is not None else None
        self._disconnect()
        file, self.file = self.file, None
        return file.commit() if file is not None else None

    def discard(self) -> None:
        """End the recording and leave no file behind (a run that never started)."""
        if self.rec is None:
            return
        self._disconnect()
        if self.file is not None:
            self.file.discard()
            self.file = None

    def _disconnect(self) -> None:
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
    """TTC, headway and the paper's reward features of logged rows (``runtime.scoring.reward``)."""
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


def _entity_columns(rrd_path: str | Path, entity: str, component: str):
    """(steps, the component's values flattened) of every chunk of ``entity`` that logs ``component`` on the
    step timeline, read with Rerun's own reader (``rerun.chunk.RrdReader``), so as a viewer would."""
    from rerun.chunk import RrdReader

    want = "/" + entity.strip("/")
    for chunk in RrdReader(str(rrd_path)).stream().to_chunks():
        batch = chunk.to_record_batch()
        path = (batch.schema.metadata or {}).get(b"rerun:entity_path", b"").decode()
        if path == want and component in batch.schema.names and "step" in batch.schema.names:
            # list<...> per row: one value each
            yield (np.asarray(batch.column("step").to_numpy(zero_copy_only=False), dtype=np.int64),
                   batch.column(component).flatten())


def read_series(rrd_path: str | Path, entity: str) -> tuple[np.ndarray, np.ndarray]:
    """(steps, values) of one scalar series of a saved recording, sorted by step."""
    steps: list[np.ndarray] = []
    values: list[np.ndarray] = []
    for s, col in _entity_columns(rrd_path, entity, "Scalars:scalars"):
        steps.append(s)
        values.append(np.asarray(col.to_numpy(zero_copy_only=False), dtype=np.float64))
    if not steps:
        return np.zeros(0, dtype=np.int64), np.zeros(0)
    s, v = np.concatenate(steps), np.concatenate(values)
    order = np.argsort(s, kind="stable")
    return s[order], v[order]


def read_texts(rrd_path: str | Path, entity: str) -> list[str]:
    """The text log of one entity of a saved recording (``supervisor/events``, ``driver/events``, ...), in
    step order."""
    rows = [(int(k), str(text)) for s, col in _entity_columns(rrd_path, entity, "TextLog:text")
            for k, text in zip(s, col.to_pylist())]
    return [text for _, text in sorted(rows, key=lambda r: r[0])]
