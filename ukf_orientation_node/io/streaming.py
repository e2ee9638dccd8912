"""``ukf_batch`` over logs of any length: the filter, the CSV and the evaluation in chunks.

Memory is the log's input arrays plus a few chunks, whatever its length:

* the filter runs chunk after chunk through :meth:`QuaternionUKF.run`, which continues from its
  state, so the estimate equals one :func:`run_filter` over the whole log sample for sample; the
  CSV holds the samples the input rules used (what the node publishes), the summary counts the rest;
* each chunk's CSV rows are formatted at once (:mod:`ukf_orientation_node.io.csvfast`) and written
  under a temporary name that is renamed when the file is complete;
* observers (the evaluation against Vicon, :class:`~ukf_orientation_node.offline.evaluation.StreamingEvaluation`)
  get each chunk's estimate and accumulate sums instead of keeping every quaternion and covariance;
* the RTS smoother's backward pass needs, per sample, the filtered state and the prediction
  into it with its cross-covariance (q, omega, P, q-, omega-, P-, C: 122 float64 = 976 B with t,
  the sample's index, its outcome and the two flags 995 B; used samples only): they go to two
  binary files in a temporary folder next to the output (10 GB at 10 M samples), are read back
  window by window from the end and the smoothed states written over the filtered ones (each
  stretch between filter restarts on its own); the CSV is then written front to back. In 6-D the
  smoother's zero-phase accelerometer needs one pass before that (:func:`zero_phase_chunks`: the
  online filter and the low-pass's forward sweep into a third file of the inputs, 121 B per
  sample, its backward sweep window by window from the end). Float64 all the way, so the smoothed
  CSV equals the in-memory smoother's.

The filter runs in a worker thread (its compiled loop releases the GIL) while the main thread
formats and writes the previous chunk.
"""
from __future__ import annotations

import itertools
import os
import queue
import shutil
import tempfile
import threading
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import NamedTuple

import numpy as np

from imu_replay_node.sensor import quaternion as quat
from imu_replay_node.sensor.calibration import ImuCalibration, calibrated_samples
from ukf_orientation_node.io import csvfast
from ukf_orientation_node.core.ukf import (USED_AFTER_RESTART, FilterConfig, FilterStatus, QuaternionUKF,
                                           ZeroPhaseLowpass, rts_smooth)

#: Samples per chunk (about 50 MB of working arrays with the CSV text).
CHUNK = 65_536

class Chunk(NamedTuple):
    """A stretch of SI input: stamps ``t`` (n,) s, ``gyro`` (n, 3) rad/s, ``accel`` (n, 3) m/s^2,
    body frame; optionally the magnetometer ``mag`` (n, 3) tesla with NaN rows where none, the
    receive times ``received`` (n,) s (a bag's log times) and the smoother's zero-phase
    accelerometer ``accel_lowpassed`` (n, 3) m/s^2 (:func:`zero_phase_chunks`)."""

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    mag: np.ndarray | None = None
    received: np.ndarray | None = None
    accel_lowpassed: np.ndarray | None = None


def imu_chunks(t: np.ndarray, counts: np.ndarray, calibration: ImuCalibration, chunk: int = CHUNK,
               start: int = 0, stop: int | None = None) -> Iterator[Chunk]:
    """Calibrated chunks of a raw log (``counts`` in any numeric dtype) through
    :func:`calibrated_samples`, the one counts-to-SI conversion."""
    stop = t.shape[0] if stop is None else stop
    for a in range(start, stop, chunk):
        b = min(a + chunk, stop)
        s = calibrated_samples(t[a:b], counts[a:b], calibration)
        yield Chunk(s.t, s.gyro, s.accel)


def si_chunks(t: np.ndarray, gyro: np.ndarray, accel: np.ndarray, chunk: int = CHUNK, start: int = 0,
              stop: int | None = None, mag: np.ndarray | None = None,
              received: np.ndarray | None = None) -> Iterator[Chunk]:
    """Chunks of a log already in SI units."""
    stop = t.shape[0] if stop is None else stop
    for a in range(start, stop, chunk):
        b = min(a + chunk, stop)
        yield Chunk(t[a:b], gyro[a:b], accel[a:b], None if mag is None else mag[a:b],
                    None if received is None else received[a:b])


def _run_chunk(ukf: QuaternionUKF, c: Chunk, keep_predictions: bool = False):
    return ukf.run(c.t, c.gyro, c.accel, keep_predictions=keep_predictions, mag=c.mag, received=c.received,
                   accel_lowpassed=c.accel_lowpassed)


# -- CSV -------------------------------------------------------------------------------------------------
class CsvStream:
    """The batch CSV written chunk by chunk under ``.<name>.<random>.partial`` in the same folder and
    renamed to ``path`` on a clean exit of the ``with`` block (removed on any exception, Ctrl-C)."""

    def __init__(self, path: Path, columns: list[str]):
        self.path = Path(path)
        self.columns = columns
        self.rows = 0

    def __enter__(self) -> CsvStream:
        fd, self._tmp = tempfile.mkstemp(prefix=f".{self.path.name}.", suffix=".partial", dir=self.path.parent)
        self._f = os.fdopen(fd, "wb")
        self._f.write(csvfast.header(self.columns))
        return self

    def write(self, t: np.ndarray, q: np.ndarray, omega: np.ndarray, cov_diag: np.ndarray, rpy: np.ndarray,
              accel_used: np.ndarray, gyro_used: np.ndarray) -> None:
        self._f.write(csv_rows(t, q, omega, cov_diag, rpy, accel_used, gyro_used))
        self.rows += t.shape[0]

    def __exit__(self, exc_type, exc, tb) -> None:
        try:
            self._f.close()
            if exc_type is None:
                os.chmod(self._tmp, 0o644)
                os.replace(self._tmp, self.path)
        finally:
            if exc_type is not None:
                Path(self._tmp).unlink(missing_ok=True)


def csv_rows(t, q, omega, cov_diag, rpy, accel_used, gyro_used) -> bytes:
    """The CSV text of a chunk (columns of ``batch.CSV_COLUMNS``)."""
    table = np.column_stack([t, q, omega, cov_diag, rpy])
    return csvfast.format_rows(table, np.column_stack([accel_used, gyro_used]))


# -- the online filter -----------------------------------------------------------------------------------
def read_ahead(chunks: Iterator[Chunk], work: Callable[[Chunk], tuple], depth: int = 2) -> Iterator[tuple]:
    """``work(c)`` for each chunk in a worker thread, results yielded in order (at most ``depth``
    waiting): the filter of chunk k+1 runs while the caller writes chunk k. An exception in the
    worker is raised here; the worker stops when the caller stops."""
    results: queue.Queue = queue.Queue(maxsize=depth)
    stop = threading.Event()
    done = object()

    def worker() -> None:
        try:
            for c in chunks:
                item = work(c)
                while not stop.is_set():
                    try:
                        results.put(item, timeout=0.1)
                        break
                    except queue.Full:
                        continue
                if stop.is_set():
                    return
            results.put(done)
        except BaseException as exc:  # noqa: BLE001 - handed to the caller
            results.put(exc)

    thread = threading.Thread(target=worker, name="ukf-stream", daemon=True)
    thread.start()
    try:
        while True:
            item = results.get()
            if item is done:
                return
            if isinstance(item, BaseException):
                raise item
            yield item
    finally:
        stop.set()
        thread.join()


@dataclass(frozen=True)
class StreamSummary:
    """What a streamed run reports: samples read, rows written (the used samples) and the filter's
    counters at the end (the input rules' drops among them)."""

    samples: int
    rows: int
    status: FilterStatus


class TooFewRows(ValueError):
    """A streamed run used fewer samples than its caller asked for (``min_rows``): its CSV was not
    written, and a file already at that path is kept as it was."""

    def __init__(self, summary: StreamSummary, min_rows: int):
        super().__init__(f"expected at least {min_rows} usable samples, got {summary.rows}")
        self.summary = summary


def _require_rows(summary: StreamSummary, min_rows: int) -> StreamSummary:
    """``summary``, or :class:`TooFewRows` (raised inside the CSV's ``with`` block, so the partial file goes)."""
    if summary.rows < min_rows:
        raise TooFewRows(summary, min_rows)
    return summary


def stream_filter(chunks: Iterator[Chunk], config: FilterConfig, csv_path: Path, columns: list[str],
                  observers: Sequence = (), min_rows: int = 0) -> StreamSummary:
    """The online filter over ``chunks`` into the CSV at ``csv_path`` (the used samples); each of
    ``observers`` (e.g. :class:`~ukf_orientation_node.offline.evaluation.StreamingEvaluation`) gets
    ``add(index, t, q, cov)`` per chunk: the used samples' input indices, stamps, quaternions and
    covariances. Memory independent of the log's length. Fewer than ``min_rows`` used samples:
    :class:`TooFewRows`, nothing written."""
    ukf = QuaternionUKF(config)
    read = [0]

    def work(c: Chunk):
        out = _run_chunk(ukf, c)
        used = out.used
        index = read[0] + np.flatnonzero(used)
        read[0] += out.t.shape[0]
        return (index, *(x[used] for x in (out.t, out.q, out.omega, out.covariance, out.accel_used, out.gyro_used)))

    with CsvStream(csv_path, columns) as w:
        for index, t, q, omega, cov, a_used, g_used in read_ahead(chunks, work):
            w.write(t, q, omega, np.diagonal(cov, axis1=1, axis2=2)[:, :6], quat.to_euler_zyx(q), a_used, g_used)
            for o in observers:
                o.add(index, t, q, cov)
        return _require_rows(StreamSummary(read[0], w.rows, ukf.status), min_rows)


# -- the smoother ----------------------------------------------------------------------------------------
def smoother_records(n: int = 6) -> tuple[np.dtype, np.dtype]:
    """Per-sample records of the smoother's temporary files for an n-state filter (6, or 9 with
    the gyro bias): the filtered estimate (with the sample's input index and outcome) and the
    prediction with its cross-covariance; ``v`` is omega or (omega, bias)."""
    filtered = np.dtype([("t", "<f8"), ("index", "<i8"), ("q", "<f8", (4,)), ("v", "<f8", (n - 3,)),
                         ("cov", "<f8", (n, n)), ("accel_used", "u1"), ("gyro_used", "u1"), ("outcome", "i1")])
    predicted = np.dtype([("q", "<f8", (4,)), ("v", "<f8", (n - 3,)), ("cov", "<f8", (n, n)), ("cross", "<f8", (n, n))])
    return filtered, predicted


#: Per-sample records of the 6-D smoother's input file (:func:`zero_phase_chunks`): the input, the
#: online estimate and whether the input rules used the sample; ``lowpassed`` holds the forward
#: sweep's world-frame low-pass, then the zero-phase accelerometer (body frame).
INPUT_RECORD = np.dtype([("t", "<f8"), ("received", "<f8"), ("gyro", "<f8", (3,)), ("accel", "<f8", (3,)),
                         ("q", "<f8", (4,)), ("lowpassed", "<f8", (3,)), ("used", "u1")])

#: Temporary disk per sample of ``--smooth`` (bytes), 6-state filter with the zero-phase accelerometer
#: (9 states: ``smoother_records(9)``; 9-D runs without :data:`INPUT_RECORD`).
SMOOTH_BYTES_PER_SAMPLE = sum(d.itemsize for d in smoother_records(6)) + INPUT_RECORD.itemsize


def _state_vectors(out) -> np.ndarray:
    """The filter's vector state per sample: omega, or (omega, bias) with the bias state."""
    return out.omega if out.gyro_bias is None else np.hstack([out.omega, out.gyro_bias])


def _read(f, dtype: np.dtype, a: int, b: int) -> np.ndarray:
    f.seek(a * dtype.itemsize)
    return np.fromfile(f, dtype=dtype, count=b - a)


def _smooth_window(rec: np.ndarray, prec: np.ndarray, decouple: bool) -> None:
    """The backward pass over one window of records, in place, each stretch between filter
    restarts on its own (a restart's row starts a stretch: the row before it ends the previous);
    ``decouple``: the gain split about the vertical (``QuaternionUKF.smoother_decouples``)."""
    q, v, cov = (np.ascontiguousarray(rec[k]) for k in ("q", "v", "cov"))
    pred = [np.ascontiguousarray(prec[k]) for k in ("q", "v", "cov", "cross")]
    cuts = [0, *(np.flatnonzero(rec["outcome"][1:] == USED_AFTER_RESTART) + 1).tolist(), len(rec)]
    for a, b in zip(cuts[:-1], cuts[1:]):
        if b - a > 1:
            part = [np.ascontiguousarray(x[a:b]) for x in (q, v, cov)]
            rts_smooth(*part, *(np.ascontiguousarray(x[a:b]) for x in pred), decouple)
            for x, y in zip((q, v, cov), part):
                x[a:b] = y
    rec["q"], rec["v"], rec["cov"] = q, v, cov


def zero_phase_chunks(chunks: Iterator[Chunk], config: FilterConfig, path: Path, chunk: int = CHUNK) -> Iterator[Chunk]:
    """``chunks`` again, each with the 6-D smoother's zero-phase accelerometer
    (``Chunk.accel_lowpassed``; :func:`~ukf_orientation_node.core.ukf.zero_phase_accel`, here in
    windows): the online filter (``config``) and the forward sweep run chunk by chunk into the file
    ``path`` (:data:`INPUT_RECORD`), the backward sweep over it window by window from the end; then
    the file is read back front to back. Equal to the in-memory smoother's, sample for sample."""
    lowpass = ZeroPhaseLowpass(config.smoother_zero_phase_seconds)
    ukf = QuaternionUKF(config)
    n = 0
    with open(path, "wb") as f:
        for c in chunks:
            out = _run_chunk(ukf, c)
            rec = np.empty(out.t.shape[0], INPUT_RECORD)
            rec["t"], rec["gyro"], rec["accel"], rec["q"], rec["used"] = out.t, c.gyro, c.accel, out.q, out.used
            rec["received"] = np.nan if c.received is None else c.received
            rec["lowpassed"] = lowpass.forward(out.t, out.q, rec["accel"], out.used)
            rec.tofile(f)
            n += rec.shape[0]
    with open(path, "r+b") as f:
        for a in range(((max(n, 1) - 1) // chunk) * chunk, -1, -chunk):
            rec = _read(f, INPUT_RECORD, a, min(a + chunk, n))
            rec["lowpassed"] = lowpass.backward(rec["t"], rec["q"], rec["lowpassed"], rec["used"])
            f.seek(a * INPUT_RECORD.itemsize)
            rec.tofile(f)
    with open(path, "rb") as f:
        for a in range(0, n, chunk):
            rec = _read(f, INPUT_RECORD, a, min(a + chunk, n))
            yield Chunk(*(np.ascontiguousarray(rec[k]) for k in ("t", "gyro", "accel")), None,
                        np.ascontiguousarray(rec["received"]), np.ascontiguousarray(rec["lowpassed"]))


def stream_smoother(chunks: Iterator[Chunk], config: FilterConfig, csv_path: Path, columns: list[str],
                    observers: Sequence = (), chunk: int = CHUNK, min_rows: int = 0) -> StreamSummary:
    """The RTS smoother over ``chunks`` (a whole log from a fresh filter) into the CSV, equal to
    ``run_filter(..., smooth=True)`` on the used samples; temporary disk
    :data:`SMOOTH_BYTES_PER_SAMPLE` per used sample in a hidden folder next to ``csv_path``
    (removed at the end, also on errors). Runs ``config.offline()``, in 6-D with the zero-phase
    accelerometer (:func:`zero_phase_chunks`, one more pass). Fewer than ``min_rows`` used
    samples: :class:`TooFewRows`, nothing written."""
    chunks = iter(chunks)
    first = next(chunks, None)
    chunks = itertools.chain([] if first is None else [first], chunks)
    nine = first is not None and first.mag is not None
    store = Path(tempfile.mkdtemp(prefix=f".{Path(csv_path).name}.", suffix=".smoother", dir=Path(csv_path).parent))
    try:
        if config.smoother_zero_phase(nine):
            chunks = zero_phase_chunks(chunks, config, store / "inputs.bin", chunk)
        config = config.offline(nine)
        ukf = QuaternionUKF(config)
        filtered_dtype, predicted_dtype = smoother_records(config.state_size)
        n = read = 0
        with open(store / "filtered.bin", "wb") as ff, open(store / "predicted.bin", "wb") as fp:
            for c in chunks:
                out = _run_chunk(ukf, c, keep_predictions=True)
                used = out.used
                k = int(used.sum())
                rec = np.empty(k, filtered_dtype)
                rec["t"], rec["index"], rec["q"] = out.t[used], read + np.flatnonzero(used), out.q[used]
                rec["v"], rec["cov"] = _state_vectors(out)[used], out.covariance[used]
                rec["accel_used"], rec["gyro_used"], rec["outcome"] = out.accel_used[used], out.gyro_used[used], \
                    out.outcome[used]
                rec.tofile(ff)
                prec = np.empty(k, predicted_dtype)
                prec["q"], prec["v"], prec["cov"], prec["cross"] = (x[used] for x in out.predictions)
                prec.tofile(fp)
                n += k
                read += out.t.shape[0]
        # backward: windows [a, b] from the end; row b is the (already smoothed) start of the later window
        with open(store / "filtered.bin", "r+b") as ff, open(store / "predicted.bin", "rb") as fp:
            last = None
            for a in range(((max(n, 1) - 1) // chunk) * chunk, -1, -chunk):
                b = min(a + chunk, n - 1)
                if b <= a:
                    last = _read(ff, filtered_dtype, a, a + 1)[0].copy() if n else None
                    continue
                rec = _read(ff, filtered_dtype, a, b + 1)
                if last is not None:
                    rec[-1] = last
                _smooth_window(rec, _read(fp, predicted_dtype, a, b + 1), ukf.smoother_decouples)
                last = rec[0].copy()
                ff.seek(a * filtered_dtype.itemsize)
                rec[:-1].tofile(ff)
        with open(store / "filtered.bin", "rb") as ff, CsvStream(csv_path, columns) as w:
            for a in range(0, n, chunk):
                rec = _read(ff, filtered_dtype, a, min(a + chunk, n))
                q, cov = np.ascontiguousarray(rec["q"]), rec["cov"]
                w.write(rec["t"], q, rec["v"][:, :3], np.diagonal(cov, axis1=1, axis2=2)[:, :6], quat.to_euler_zyx(q),
                        rec["accel_used"], rec["gyro_used"])
                for o in observers:
                    o.add(rec["index"], rec["t"], q, cov)
            return _require_rows(StreamSummary(read, w.rows, ukf.status), min_rows)
    finally:
        shutil.rmtree(store, ignore_errors=True)
