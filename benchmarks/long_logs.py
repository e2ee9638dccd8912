"""Long logs through ``ukf_batch``: wall time and peak resident memory against log length.

A real rig log (``imuRaw<N>.mat``, default dataset 1) is tiled into temporary ``.mat`` files of
the requested sample counts (uint16 counts as the rig writes them, times shifted to continue),
its Vicon log copied beside them; ``ukf_batch --data-dir ... --dataset N`` (online, and with
``--smooth``) runs on each as a separate process. Peak RSS is the child's ``ru_maxrss``
(``os.wait4``). Writes the ``long_logs`` section of ``benchmarks/results.md``.

    python benchmarks/long_logs.py --data-dir ../shared/data/hw2_p2 --samples 1000000 10000000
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


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (rig logs)")
    ap.add_argument("--dataset", default="1")
    ap.add_argument("--samples", nargs="+", type=int, default=[1_000_000, 10_000_000])
    ap.add_argument("--modes", nargs="+", default=["online", "smooth"], choices=["online", "smooth"])
    ap.add_argument("--out", type=Path, default=_common.BENCH_DIR, help="folder of results.md (default benchmarks/)")
    args = ap.parse_args(argv)
    started = time.monotonic()
    rows, records = [], []
    for n in args.samples:
        work = Path(tempfile.mkdtemp(prefix="ukf_long_logs_"))
        try:
            t0 = time.perf_counter()
            tiled_log(args.data_dir / "imu" / f"imuRaw{args.dataset}.mat", n, work / "imu" / f"imuRaw{args.dataset}.mat")
            vicon = args.data_dir / "vicon" / f"viconRot{args.dataset}.mat"
            if vicon.is_file():
                (work / "vicon").mkdir()
                shutil.copy(vicon, work / "vicon" / vicon.name)
            size_mb = (work / "imu" / f"imuRaw{args.dataset}.mat").stat().st_size / 2 ** 20
            print(f"{n:,} samples: log {size_mb:.0f} MB written in {time.perf_counter() - t0:.0f} s", flush=True)
            for mode in args.modes:
                out = work / f"out_{mode}"
                cmd = [sys.executable, "-m", "ukf_orientation_node.batch", "--data-dir", str(work), "--dataset",
                       args.dataset, "--out", str(out)] + (["--smooth"] if mode == "smooth" else [])
                wall, rss, code, tail = run_measured(cmd)
                csv = out / f"estimate{args.dataset}.csv"
                csv_mb = csv.stat().st_size / 2 ** 20 if csv.exists() else float("nan")
                lines = sum(1 for _ in csv.open("rb")) - 1 if csv.exists() else -1
                ok = code == 0 and lines == n
                rec = dict(samples=n, mode=mode, wall_s=wall, peak_rss_mb=rss, exit=code, csv_rows=lines,
                           csv_mb=csv_mb, log_mb=size_mb, ok=ok, stderr=tail if code else "")
                records.append(rec)
                rows.append([f"{n:,}", mode, f"{wall:.1f}", f"{rss:.0f}", f"{1e6 * wall / n:.1f}",
                             f"{csv_mb:,.0f}", "yes" if ok else f"NO (exit {code}, {lines} rows)"])
                print(f"  {mode:6s}: {wall:7.1f} s, peak RSS {rss:6.0f} MB, CSV {csv_mb:,.0f} MB, "
                      f"{'ok' if ok else 'FAILED ' + tail}", flush=True)
                shutil.rmtree(out, ignore_errors=True)
        finally:
            shutil.rmtree(work, ignore_errors=True)
    elapsed = time.monotonic() - started
    text = f"""## Long logs through `ukf_batch` (`benchmarks/long_logs.py`)

Command: `{_common.command_line()}` (run time {elapsed:.0f} s).

Rig dataset {args.dataset} tiled to each length (uint16 counts, times continuing; the Vicon log
covers the first copy), `ukf_batch --data-dir ... --dataset {args.dataset}` in its own process;
wall time and peak RSS (`ru_maxrss`) of that process, CSV written and counted.
`--smooth` keeps the forward pass on disk (float64, 986 B per sample, removed at the end).

{_common.md_table(['samples', 'mode', 'wall [s]', 'peak RSS [MB]', 'us/sample', 'CSV [MB]', 'all rows written'], rows)}

### Machine

{_common.machine_table()}
"""
    args.out.mkdir(parents=True, exist_ok=True)
    _common.update_section(args.out / "results.md", "long_logs", text)
    (args.out / "long_logs.json").write_text(json.dumps(dict(command=_common.command_line(), runs=records,
                                                             machine=_common.machine_info(), elapsed_s=elapsed),
                                                        indent=1))
    print(text)
    return 0 if all(r["ok"] for r in records) else 1


if __name__ == "__main__":
    sys.exit(main())
