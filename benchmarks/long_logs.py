"""Long logs through ``ukf_batch``: wall time and peak resident memory against log length.

``--input mat`` (default): a real rig log (``imuRaw<N>.mat``, default dataset 1) is tiled into
temporary ``.mat`` files of the requested sample counts (uint16 counts as the rig writes them,
times shifted to continue), its Vicon log copied beside them; ``ukf_batch --data-dir ...
--dataset N`` (online, and with ``--smooth``) runs on each as a separate process. Writes the
``long_logs`` section of ``benchmarks/results.md``.

``--input bag``: the same log calibrated (shipped calibration, SI units) and tiled into a rosbag2
bag (mcap, written by rosbags as ``ukf_batch --bag`` and ``orientation_recorder`` write them:
uncompressed 1 MiB chunks) of that many ``sensor_msgs/Imu`` messages on ``/imu/data_raw``
(header stamps = the tiled times, frame ``imu_link``); ``ukf_batch --input BAG`` (the generic
defaults, as users run it) online and with ``--smooth``. Writes the ``long_bags`` section.

Peak RSS is the child's ``ru_maxrss`` (``os.wait4``).

    python benchmarks/long_logs.py --data-dir ../shared/data/hw2_p2 --samples 1000000 10000000
    python benchmarks/long_logs.py --data-dir ../shared/data/hw2_p2 --input bag --samples 1000000 10000000
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import json  # noqa: E402
import os  # noqa: E402
import shutil  # noqa: E402
import subprocess  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402

import numpy as np  # noqa: E402
from scipy import io  # noqa: E402


def tiled_log(src: Path, n: int, dst: Path) -> None:
    """``src``'s rig log repeated to ``n`` samples, each copy's times continuing the previous one."""
    data = io.loadmat(str(src))
    vals, ts = data["vals"], data["ts"][0].astype(float)
    period = float(np.median(np.diff(ts)))
    span = ts[-1] - ts[0] + period
    reps = -(-n // ts.size)
    t = (ts[None, :] + span * np.arange(reps)[:, None]).ravel()[:n]
    v = np.tile(vals, (1, reps))[:, :n].astype(vals.dtype)
    dst.parent.mkdir(parents=True, exist_ok=True)
    io.savemat(str(dst), {"vals": v, "ts": t[None, :]})


def tiled_bag(data_dir: Path, dataset: str, n: int, dst: Path, block: int = 65_536) -> None:
    """Dataset ``dataset`` calibrated and tiled to ``n`` ``sensor_msgs/Imu`` messages (times
    continuing as in :func:`tiled_log`) in an mcap bag at ``dst``; the CDR bytes are built with numpy
    from one ``serialize_message`` template (the layout of ``ukf_orientation_node.io.cdr``)."""
    from rclpy.serialization import serialize_message
    from rosbags.rosbag2 import StoragePlugin, Writer
    from rosbags.typesys import Stores, get_typestore

    from imu_replay_node.ros.messages import raw_imu_message
    from ukf_orientation_node.io import cdr
    t, gyro, accel, _imu, _vicon = _common.load_signals(data_dir, dataset)
    period = float(np.median(np.diff(t)))
    span = t[-1] - t[0] + period
    template = np.frombuffer(serialize_message(raw_imu_message(float(t[0]), "imu_link", accel[0], gyro[0],
                                                               np.full(3, 0.01), np.full(3, 1e-4))), np.uint8)
    body = 4 + ((12 + int(template[12:16].view("<u4")[0]) + 7) & ~7)
    assert template.size == body + cdr.IMU_BODY
    with Writer(dst, version=9, storage_plugin=StoragePlugin.MCAP) as w:
        conn = w.add_connection("/imu/data_raw", "sensor_msgs/msg/Imu", typestore=get_typestore(Stores.ROS2_JAZZY))
        for a in range(0, n, block):
            k = np.arange(a, min(a + block, n))
            i = k % t.size
            ns = np.rint((t[i] + span * (k // t.size)) * 1e9).astype(np.int64)
            rows = np.tile(template, (k.size, 1))
            rows[:, 4:8] = (ns // 1_000_000_000).astype("<i4")[:, None].view(np.uint8)
            rows[:, 8:12] = (ns % 1_000_000_000).astype("<u4")[:, None].view(np.uint8)
            rows[:, body + cdr.IMU_GYRO:body + cdr.IMU_GYRO + 24] = gyro[i].astype("<f8").view(np.uint8)
            rows[:, body + cdr.IMU_ACCEL:body + cdr.IMU_ACCEL + 24] = accel[i].astype("<f8").view(np.uint8)
            for stamp, row in zip(ns.tolist(), rows):
                w.write(conn, stamp, row.tobytes())


def run_measured(cmd: list[str]) -> tuple[float, float, int, str]:
    started = time.perf_counter()
    with tempfile.TemporaryFile() as err:
        proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=err)
        _, status, usage = os.wait4(proc.pid, 0)
        wall = time.perf_counter() - started
        proc.returncode = os.waitstatus_to_exitcode(status)
        err.seek(0)
        tail = err.read().decode()[-400:]
    return wall, usage.ru_maxrss / 1024.0, proc.returncode, tail


def _input_files(kind: str, args, n: int, work: Path) -> tuple[list[str], Path, float, float]:
    """Write the tiled input of ``n`` samples into ``work``: (ukf_batch arguments, the CSV it
    writes, input size MB, seconds taken to write it)."""
    t0 = time.perf_counter()
    if kind == "bag":
        bag = work / "long"
        tiled_bag(args.data_dir, args.dataset, n, bag)
        size = sum(f.stat().st_size for f in bag.iterdir()) / 2 ** 20
        return ["--input", str(bag)], work / "long.csv", size, time.perf_counter() - t0
    mat = work / "imu" / f"imuRaw{args.dataset}.mat"
    tiled_log(args.data_dir / "imu" / f"imuRaw{args.dataset}.mat", n, mat)
    vicon = args.data_dir / "vicon" / f"viconRot{args.dataset}.mat"
    if vicon.is_file():
        (work / "vicon").mkdir()
        shutil.copy(vicon, work / "vicon" / vicon.name)
    return (["--data-dir", str(work), "--dataset", args.dataset], work / f"estimate{args.dataset}.csv",
            mat.stat().st_size / 2 ** 20, time.perf_counter() - t0)


SECTION = {"mat": "long_logs", "bag": "long_bags"}


def _text(kind: str, args, rows, elapsed: float) -> str:
    head = ['samples', 'mode', 'wall [s]', 'peak RSS [MB]', 'us/sample', 'CSV [MB]', 'all rows written']
    if kind == "mat":
        return f"""## Long logs through `ukf_batch` (`benchmarks/long_logs.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

Rig dataset {args.dataset} tiled to each length (uint16 counts, times continuing; the Vicon log
covers the first copy), `ukf_batch --data-dir ... --dataset {args.dataset}` in its own process;
wall time and peak RSS (`ru_maxrss`) of that process, CSV written and counted.
`--smooth` keeps the forward pass on disk (float64, 986 B per sample, removed at the end).

{_common.md_table(head, rows)}

### Machine

{_common.machine_table()}
"""
    return f"""## Long bags through `ukf_batch --input` (`benchmarks/long_logs.py --input bag`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

Rig dataset {args.dataset} calibrated (shipped calibration) and tiled to each length (times
continuing) as `sensor_msgs/Imu` messages on `/imu/data_raw` in an mcap bag written by rosbags
(uncompressed 1 MiB chunks, as `orientation_recorder` and `ukf_batch --bag` write them; 371 B per
message on disk); `ukf_batch --input BAG` with the generic defaults in its own process: the bag
read chunk by chunk (`ukf_orientation_node.io.bag_reader`), filtered, CSV written and counted. Wall
time and peak RSS (`ru_maxrss`) of that process; "bag written" is this script writing the input.

{_common.md_table(head + ['bag [MB]', 'bag written [s]'], rows)}

### Machine

{_common.machine_table()}
"""


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (rig logs)")
    ap.add_argument("--dataset", default="1")
    ap.add_argument("--samples", nargs="+", type=int, default=[1_000_000, 10_000_000])
    ap.add_argument("--modes", nargs="+", default=["online", "smooth"], choices=["online", "smooth"])
    ap.add_argument("--input", nargs="+", default=["mat"], choices=["mat", "bag"], dest="inputs",
                    help="mat: tiled rig .mat through --data-dir (section long_logs); bag: tiled mcap bag "
                         "through --input (section long_bags)")
    ap.add_argument("--work-dir", type=Path, help="where the temporary logs go (default: the system temp dir)")
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="folder of results.md (default benchmarks/)")
    args = ap.parse_args(argv)
    ok_all = True
    for kind in args.inputs:
        started = time.monotonic()
        rows, records = [], []
        for n in args.samples:
            work = Path(tempfile.mkdtemp(prefix="ukf_long_logs_", dir=args.work_dir))
            try:
                source, csv, size_mb, written_s = _input_files(kind, args, n, work)
                print(f"{n:,} samples: {kind} {size_mb:.0f} MB written in {written_s:.0f} s", flush=True)
                for mode in args.modes:
                    out = work / f"out_{mode}"
                    cmd = [sys.executable, "-m", "ukf_orientation_node.offline.batch", *source, "--out", str(out)] + (
                        ["--smooth"] if mode == "smooth" else [])
                    wall, rss, code, tail = run_measured(cmd)
                    csv_out = out / csv.name
                    csv_mb = csv_out.stat().st_size / 2 ** 20 if csv_out.exists() else float("nan")
                    lines = sum(1 for _ in csv_out.open("rb")) - 1 if csv_out.exists() else -1
                    ok = code == 0 and lines == n
                    rec = dict(input=kind, samples=n, mode=mode, wall_s=wall, peak_rss_mb=rss, exit=code,
                               csv_rows=lines, csv_mb=csv_mb, log_mb=size_mb, log_written_s=written_s, ok=ok,
                               stderr=tail if code else "")
                    records.append(rec)
                    row = [f"{n:,}", mode, f"{wall:.1f}", f"{rss:.0f}", f"{1e6 * wall / n:.1f}", f"{csv_mb:,.0f}",
                           "yes" if ok else f"NO (exit {code}, {lines} rows)"]
                    rows.append(row + ([f"{size_mb:,.0f}", f"{written_s:.0f}"] if kind == "bag" else []))
                    print(f"  {mode:6s}: {wall:7.1f} s, peak RSS {rss:6.0f} MB, CSV {csv_mb:,.0f} MB, "
                          f"{'ok' if ok else 'FAILED ' + tail}", flush=True)
                    shutil.rmtree(out, ignore_errors=True)
            finally:
                shutil.rmtree(work, ignore_errors=True)
        elapsed = time.monotonic() - started
        text = _text(kind, args, rows, elapsed)
        args.out.mkdir(parents=True, exist_ok=True)
        _common.update_section(args.out / "results.md", SECTION[kind], text)
        (args.out / f"{SECTION[kind]}.json").write_text(json.dumps(dict(command=_common.command_line(), runs=records,
                                                                        machine=_common.machine_info(),
                                                                        elapsed_s=elapsed), indent=1))
        print(text)
        ok_all = ok_all and all(r["ok"] for r in records)
    return 0 if ok_all else 1


if __name__ == "__main__":
    sys.exit(main())
