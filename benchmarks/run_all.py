#!/usr/bin/env python3
"""Run the whole benchmark suite: start-up, accuracy/speed, BROAD, node latency, scaling (``make bench``).

Command (from the project root)::

    .venv/bin/python benchmarks/run_all.py --data-dir ../shared/data/hw2_p2 [--out benchmarks]

Each benchmark runs in its own process, one after the other, with the same interpreter; each
rewrites its own section of ``<out>/results.md``. A failing benchmark does not stop the others;
the exit status is non-zero if any failed. Takes about 6-9 minutes on a 2-core machine.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402
import os  # noqa: E402
import subprocess  # noqa: E402
import time  # noqa: E402

HERE = Path(__file__).resolve().parent
#: Per-benchmark wall-clock limits, s (every wait inside the scripts has its own timeout too).
TIMEOUTS = {"startup.py": 900, "accuracy_speed.py": 900, "broad.py": 1800, "node_latency.py": 600, "scaling.py": 900}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, required=True, help="folder with imu/ and vicon/ (hw2_p2)")
    ap.add_argument("--broad-dir", type=Path, default=_common.REPO.parent / "shared" / "data" / "broad",
                    help="folder with BROAD trials (*.mat) for broad.py")
    ap.add_argument("--datasets", nargs="+", default=["1", "2", "3"], help="datasets of the accuracy benchmark")
    ap.add_argument("--out", type=Path, default=HERE, help="output folder (default benchmarks/)")
    ap.add_argument("--node-factor", type=int, default=100, help="length of scaling.py's node feed (x dataset 1)")
    args = ap.parse_args(argv)

    out = args.out.resolve()
    try:                      # the children run in the project root: pass paths valid there
        out_arg = str(out.relative_to(_common.REPO))
    except ValueError:
        out_arg = str(out)
    data_dir = args.data_dir if args.data_dir.is_absolute() else Path(os.path.relpath(args.data_dir.resolve(),
                                                                                      _common.REPO))
    common = ["--data-dir", str(data_dir), "--out", out_arg]
    jobs = [
        ("startup.py", ["--out", out_arg]),
        ("accuracy_speed.py", common + ["--datasets", *args.datasets]),
        ("broad.py", ["--data-dir", str(Path(os.path.relpath(args.broad_dir.resolve(), _common.REPO))), "--cv",
                      "--out", out_arg]),
        ("node_latency.py", common),
        ("scaling.py", common + ["--node-factor", str(args.node_factor)]),
    ]
    started = time.monotonic()
    failed = []
    for script, extra in jobs:
        cmd = [sys.executable, str(Path('benchmarks') / script), *extra]
        print(f"\n=== {' '.join(cmd)}", flush=True)
        t0 = time.monotonic()
        try:
            code = subprocess.run(cmd, cwd=_common.REPO, timeout=TIMEOUTS[script]).returncode
        except subprocess.TimeoutExpired:
            code = "timeout"
        print(f"=== {script}: {'ok' if code == 0 else f'FAILED ({code})'} in {time.monotonic() - t0:.0f} s", flush=True)
        if code != 0:
            failed.append(script)
    print(f"\nall benchmarks: {time.monotonic() - started:.0f} s; results in {args.out / 'results.md'}"
          + (f"; FAILED: {', '.join(failed)}" if failed else ""))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
