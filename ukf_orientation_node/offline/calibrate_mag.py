"""Magnetometer hard- and soft-iron calibration from a log (console script ``calibrate_mag``).

``calibrate_mag --input TRIAL.mat [--start S] [--end S] [--out FILE.yaml] [--no-refine]``

* ``--input``: a BROAD-layout ``.mat`` with ``imu_mag`` (uT; sample k at k / sampling_rate s),
  recorded while the sensor is turned through many orientations, away from magnets and iron that
  do not move with it. rosbag2 bags (``sensor_msgs/MagneticField`` on ``imu/mag``) are not read
  yet: record with ``orientation_recorder`` and convert, or fit in Python with
  :func:`imu_replay_node.sensor.magnetometer.fit_ellipsoid`.
* ``--start``/``--end``: fit only the samples in this time span (s from the first sample).
* Fits the ellipsoid (:mod:`imu_replay_node.sensor.magnetometer`: Li & Griffiths 2004 algebraic fit,
  Levenberg-Marquardt refinement) and prints the fitted field norm, the residual of ``|m|``
  before and after (uT and %), the direction cover and the matrices.
* ``--out``: writes ``ukf_orientation_node: ros__parameters: {mag_hard_iron: [x, y, z] (tesla),
  mag_soft_iron: [9 values, row-major]}`` with a header comment (units, how it was made). An
  existing file is never overwritten (exit 2, as ``ukf_batch --bag`` and the recorder do); the
  file is written under a temporary name and linked into place only when complete.

Bad input (missing or unreadable file, no magnetometer, a span without samples, too few
orientations) is one line ``calibrate_mag: error: ...`` and exit status 2.
"""
from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import yaml

from imu_replay_node.common.errors import (LogFormatError, ParameterError, check_new_path, one_line_errors,
                                           replace_text)
from imu_replay_node.sensor.logs import is_bag_path, load_broad_log, load_mat, require_broad_layout
from imu_replay_node.sensor.magnetometer import MAG_CALIBRATION_NODE, MagFit, fit_ellipsoid

PROG = "calibrate_mag"


def load_magnetometer(path: Path, start: float | None = None, end: float | None = None,
                      mag_topic: str = "/imu/mag") -> tuple[np.ndarray, np.ndarray]:
    """``(t, mag)`` of a BROAD-layout file or a rosbag2 bag (``sensor_msgs/MagneticField`` on
    ``mag_topic``): times (s from the first sample) and field (T, 3) in tesla, restricted to
    ``start <= t <= end``. Raises :class:`LogFormatError` / :class:`ParameterError` (one line)."""
    path = Path(path)
    if is_bag_path(path):
        from ukf_orientation_node.io.bag_reader import read_magnetic_field
        t, mag = read_magnetic_field(path, mag_topic)
        return _span(t - t[0], mag, start, end)
    data = load_mat(path)
    require_broad_layout(path, data, "a BROAD-layout .mat (imu_gyr, imu_acc, sampling_rate, imu_mag)",
                         "; it looks like the course rig's raw-count log, and the rig has no magnetometer")
    log = load_broad_log(path, data)
    if log.mag is None:
        raise LogFormatError(path, "imu_mag", "missing: expected the magnetometer samples (T, 3) in uT; this log "
                                              "has no magnetometer")
    return _span(log.t, log.mag, start, end)


def _span(t: np.ndarray, mag: np.ndarray, start: float | None, end: float | None) -> tuple[np.ndarray, np.ndarray]:
    """The samples with ``start <= t <= end`` (s; None: open)."""
    for name, value in (("--start", start), ("--end", end)):
        if value is not None and not math.isfinite(value):
            raise ParameterError(f"{name}: expected a finite time in s, got {value!r}")
    lo = -math.inf if start is None else start
    hi = math.inf if end is None else end
    if lo >= hi:
        raise ParameterError(f"--start {start} / --end {end}: expected start < end (s)")
    keep = (t >= lo) & (t <= hi)
    if not keep.any():
        raise ParameterError(f"--start {start} / --end {end}: no samples in that span; the log covers "
                             f"0 to {t[-1]:.3f} s")
    return t[keep], mag[keep]


def yaml_text(fit: MagFit, made_by: str) -> str:
    """The ROS 2 parameters file: a header comment (units, provenance, fit quality) and
    ``ukf_orientation_node: ros__parameters: {mag_hard_iron, mag_soft_iron}``."""
    uT = 1e6
    header = [
        "Magnetometer hard- and soft-iron calibration: ROS 2 parameters of ukf_orientation_node.",
        "Model: m_cal = mag_soft_iron @ (m - mag_hard_iron), m = the sensor's field in tesla, body frame x y z.",
        "mag_hard_iron: [x, y, z] in tesla. mag_soft_iron: 3x3, dimensionless, row-major (symmetric, det 1).",
        f"Made by: {made_by}",
        f"Fit: ellipsoid (Li & Griffiths 2004{' + Levenberg-Marquardt' if fit.iterations else ''}) on "
        f"{fit.samples} samples; fitted field norm {fit.field_norm * uT:.3f} uT;",
        f"residual of |m|: before {fit.rms_before * uT:.3f} uT RMS ({fit.rms_before_percent:.2f} %), "
        f"after {fit.rms_after * uT:.3f} uT RMS ({fit.rms_after_percent:.2f} %).",
    ]
    body = yaml.safe_dump({MAG_CALIBRATION_NODE: {"ros__parameters": fit.calibration.as_parameters()}},
                          default_flow_style=None, sort_keys=False, width=1000)
    return "".join(f"# {line}\n" for line in header) + body


def write_new_file(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` without ever replacing an existing file: written under a temporary
    name in the same folder and hard-linked into place (which fails if ``path`` appeared meanwhile)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.chmod(tmp, 0o644)
        try:
            os.link(tmp, path)
        except FileExistsError:
            raise ParameterError(f"--out {path}: already exists; refusing to overwrite it (expected a new path)") \
                from None
        except OSError:                       # a file system without hard links: exclusive create
            with open(path, "x") as f:
                f.write(text)
    finally:
        Path(tmp).unlink(missing_ok=True)


@one_line_errors
def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog=PROG, description="Fit magnetometer hard- and soft-iron corrections "
                                     "(ellipsoid fit) from a log recorded while the sensor is turned through many "
                                     "orientations; print the residual and optionally write the parameters.")
    parser.add_argument("--input", required=True, type=Path, help="BROAD-layout .mat with imu_mag (uT), or a "
                        "rosbag2 bag (folder or .mcap) with sensor_msgs/MagneticField on --mag-topic")
    parser.add_argument("--mag-topic", help="MagneticField topic of a bag (default /imu/mag)")
    parser.add_argument("--start", type=float, help="fit samples from this time on (s from the first sample)")
    parser.add_argument("--end", type=float, help="fit samples up to this time (s from the first sample)")
    parser.add_argument("--out", type=Path, help="new YAML file: ROS 2 parameters of ukf_orientation_node "
                        "(mag_hard_iron in tesla, mag_soft_iron row-major); an existing one only with --force")
    parser.add_argument("--force", action="store_true", help="replace --out if it exists (whole or not at all)")
    parser.add_argument("--no-refine", action="store_true", help="algebraic fit only (no Levenberg-Marquardt)")
    args = parser.parse_args(argv)
    if args.mag_topic is not None and args.input.exists() and not is_bag_path(args.input):
        raise ParameterError(f"--mag-topic {args.mag_topic}: names a topic of a bag, and --input {args.input} is not "
                             "one; expected a bag with it (or leave --mag-topic out)")
    if args.out is not None:
        check_new_path(args.out, "--out", replace_flag="--force", replace=args.force)
    t, mag = load_magnetometer(args.input, args.start, args.end, args.mag_topic or "/imu/mag")
    try:
        fit = fit_ellipsoid(mag, refine=not args.no_refine)
    except ParameterError as exc:
        # a magnet near the sensor for part of the log bends the samples off any one ellipsoid too
        span = "" if args.start is not None or args.end is not None else (
            "; or, if a magnet or iron was near the sensor for part of the log, fit only the stretch "
            "without it (--start/--end)")
        raise ParameterError(f"{args.input}: {exc}{span}") from None
    print(f"input:                {args.input} ({t[0]:.3f} to {t[-1]:.3f} s)")
    report = fit.report()
    print(report.replace("fit a stretch without it", "fit a stretch without it (--start/--end)"))
    if args.out is not None:
        made_by = f"{PROG} --input {args.input}"
        made_by += f" --start {args.start:g}" if args.start is not None else ""
        made_by += f" --end {args.end:g}" if args.end is not None else ""
        made_by += " --no-refine" if args.no_refine else ""
        (replace_text if args.force else write_new_file)(args.out, yaml_text(fit, " ".join(made_by.split())))
        print(f"\nwrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
