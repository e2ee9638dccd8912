"""Shared helpers of the benchmark scripts (not a benchmark itself).

* :func:`pin_threads` fixes BLAS/OpenMP/numba thread counts; every script calls it before numpy
  is imported (the scripts import this module first and numpy only afterwards).
* :func:`ros_environment` keeps ROS traffic on this machine (localhost discovery, a fixed
  benchmark domain id, logs in a temp dir) for the scripts that use rclpy.
* :func:`update_section` rewrites one marked section of ``results.md`` so that each script owns
  its own part of the file (``<!-- NAME:begin -->`` ... ``<!-- NAME:end -->``).
* :func:`machine_info` is the machine description written with every section.
"""
from __future__ import annotations

import os
import platform
import re
import shlex
import sys
import tempfile
from pathlib import Path

THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS", "NUMBA_NUM_THREADS")

#: The project root (``/work/main``) and the default output folder.
REPO = Path(__file__).resolve().parents[1]
BENCH_DIR = Path(__file__).resolve().parent
#: The course rig's logs (datasets 1-3 with Vicon), beside the project as the tests expect them.
RIG_DATA = REPO.parent / "shared" / "data" / "hw2_p2"

#: Order of the sections in results.md (a section not yet present is inserted at its place).
SECTIONS = ("startup", "accuracy_speed", "broad", "breakdown", "estimator", "node_latency", "slow_subscriber", "scaling")

#: ROS domain of the benchmarks (the tests use 1-80; the Makefile's default is 20-79).
BENCH_DOMAIN_ID = "93"


def pin_threads() -> None:
    """One BLAS/OpenMP/numba thread: timings do not depend on the thread pool
    (``UKF_BENCH_NUMBA_THREADS`` sets numba's, for the runs that measure its threads)."""
    for name in THREAD_VARS:
        os.environ[name] = "1"
    os.environ["NUMBA_NUM_THREADS"] = os.environ.get("UKF_BENCH_NUMBA_THREADS", "1")


def ros_environment(domain_id: str | None = None) -> dict:
    """Set (in ``os.environ``) and return the ROS variables of a benchmark run: localhost-only
    discovery, domain ``BENCH_DOMAIN_ID`` (``UKF_BENCH_DOMAIN_ID`` overrides), logs in a temp dir."""
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    os.environ["ROS_DOMAIN_ID"] = domain_id or os.environ.get("UKF_BENCH_DOMAIN_ID", BENCH_DOMAIN_ID)
    if not os.environ.get("UKF_BENCH_ROS_LOG_DIR"):
        os.environ["UKF_BENCH_ROS_LOG_DIR"] = tempfile.mkdtemp(prefix="ukf_bench_ros_log_")
    os.environ["ROS_LOG_DIR"] = os.environ["UKF_BENCH_ROS_LOG_DIR"]
    os.environ.setdefault("MPLBACKEND", "Agg")
    return {k: os.environ[k] for k in ("ROS_AUTOMATIC_DISCOVERY_RANGE", "ROS_DOMAIN_ID", "ROS_LOG_DIR")}


def cpu_model() -> str:
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.lower().startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def machine_info() -> dict[str, str]:
    """CPU, cores, OS, Python and library versions (those importable)."""
    import numpy as np
    info = {
        "CPU": cpu_model(),
        "cores (usable)": str(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()),
        "OS": f"{platform.system()} {platform.release()}",
        "Python": platform.python_version(),
        "numpy": np.__version__,
    }
    for mod in ("numba", "ahrs", "imufusion", "rclpy", "psutil"):
        try:
            from importlib.metadata import version
            dist = {"rclpy": "ros-jazzy-rclpy", "ahrs": "AHRS"}.get(mod, mod)
            info[mod] = version(dist)
        except Exception:  # noqa: BLE001 - not installed
            continue
    info["threads"] = ", ".join(f"{k}={os.environ.get(k, 'unset')}" for k in THREAD_VARS)
    return info


def code_state() -> str:
    """Commit of the project and the tracked source files with uncommitted changes (others edit
    the source while benchmarks run: the numbers belong to this state)."""
    import subprocess
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=REPO, capture_output=True,
                              text=True, timeout=10).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "ukf_orientation_node", "imu_replay_node",
                                "config"], cwd=REPO, capture_output=True, text=True, timeout=10).stdout.split("\n")
    except (OSError, subprocess.SubprocessError):
        return "unknown (no git)"
    changed = [line[3:] for line in dirty if line.strip()]
    return head + (f" + uncommitted changes in {', '.join(changed)}" if changed else " (clean)")


def machine_table(info: dict[str, str] | None = None) -> str:
    info = dict(info or machine_info())
    info["code under test"] = code_state()
    try:
        info["load average (1/5/15 min) at writing"] = " / ".join(f"{x:.2f}" for x in os.getloadavg())
    except OSError:
        pass
    return "| | |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in info.items())


def append_markdown(text: str, out: Path | None) -> None:
    """Append a report's markdown to ``out`` (a results file; None: nothing), ending in a newline."""
    if out is not None:
        with open(out, "a") as f:
            f.write(text + "\n")


def command_line() -> str:
    """The command that produced a section, relative to the project root where possible."""
    argv0 = Path(sys.argv[0]).resolve()
    try:
        script = str(argv0.relative_to(REPO))
    except ValueError:
        script = str(argv0)
    return " ".join(["python", shlex.quote(script)] + [shlex.quote(a) for a in sys.argv[1:]])


HEADER = """# Benchmarks of ukf_orientation

Measured numbers, written by the scripts in `benchmarks/` (see `benchmarks/README.md`). Each
section below is owned by one script and rewritten when that script runs; `benchmarks/run_all.py`
(`make bench`) runs all three.
"""


def update_section(path: Path, name: str, body: str) -> None:
    """Replace section ``name`` of ``path`` (markdown) with ``body``, inserting it in the order of
    :data:`SECTIONS` when absent; other sections are kept byte for byte."""
    begin, end = f"<!-- {name}:begin -->", f"<!-- {name}:end -->"
    block = f"{begin}\n{body.strip()}\n{end}"
    text = path.read_text() if path.exists() else HEADER
    pattern = re.compile(re.escape(begin) + r".*?" + re.escape(end), re.S)
    if pattern.search(text):
        text = pattern.sub(lambda _m: block, text, count=1)
    else:
        # insert before the first present section that comes later in SECTIONS
        later = SECTIONS[SECTIONS.index(name) + 1:] if name in SECTIONS else ()
        pos = None
        for other in later:
            i = text.find(f"<!-- {other}:begin -->")
            if i >= 0:
                pos = i
                break
        if pos is None:
            text = text.rstrip("\n") + "\n\n" + block + "\n"
        else:
            text = text[:pos] + block + "\n\n" + text[pos:]
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(text)
    tmp.replace(path)


def md_table(head: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def load_signals(data_dir: str | Path, dataset: int | str):
    """Calibrated signals of a dataset with the shipped calibration: (t, gyro rad/s, accel m/s^2, imu, vicon).

    ``t`` goes through ROS stamps (``quantize_to_stamps``) exactly as in ``batch.run_log``.
    """
    from imu_replay_node.sensor.logs import load_dataset
    from imu_replay_node.sensor.calibration import calibrated_samples
    from imu_replay_node.sensor.calibration import load_calibration
    imu, vicon = load_dataset(data_dir, dataset)
    cal = load_calibration()
    s = calibrated_samples(imu.t, imu.counts, cal)
    return s.t, s.gyro, s.accel, imu, vicon
