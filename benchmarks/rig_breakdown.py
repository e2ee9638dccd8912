#!/usr/bin/env python3
"""Where the rig loses: online filter against smoother over time, and the frozen-gyro gaps.

Command (from the project root)::

    .venv/bin/python benchmarks/rig_breakdown.py [--data-dir ../shared/data/hw2_p2] [--sim-logs 12]
        [--out benchmarks]

1. Datasets 1-3 with the shipped calibration and rig profile (``config/calibration.yaml``,
   ``config/penn_rig.yaml``; both fitted on these logs, so in-sample), online filter and RTS
   smoother (what ``estimate_rot`` returns): rotation-angle error (initial yaw aligned, as
   ``evaluation.accuracy``) split into its heading (about the world vertical) and inclination
   parts, per phase: before the first frozen-gyro gap, inside gaps, the 5 s after a gap, later.
2. The simulator (``imu_replay_node.sensor.simulator``) with known truth: the same logs (seeds) with and
   without frozen-gyro episodes, calibrated with the simulator's true constants: what the gaps
   cost the filter and the smoother, and how much of it is heading.

Writes ``<out>/rig_breakdown.md`` and ``<out>/rig_breakdown.png``.
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
import _common  # noqa: E402

_common.pin_threads()

import argparse  # noqa: E402

import numpy as np  # noqa: E402

from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from imu_replay_node.sensor.calibration import calibrated_samples  # noqa: E402
from imu_replay_node.sensor.calibration import load_calibration  # noqa: E402
from imu_replay_node.sensor.logs import load_dataset  # noqa: E402
from imu_replay_node.sensor import simulator  # noqa: E402
from imu_replay_node.sensor.stamps import quantize_to_stamps  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config, rig_params_file  # noqa: E402
from ukf_orientation_node.offline.evaluation import align_yaw, match_vicon  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, warm_up  # noqa: E402

PHASES = ("before the first gap", "inside a gap", "5 s after a gap", "later")


def split_errors(q_est: np.ndarray, q_true: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rotation angle, heading and inclination parts of the world-frame error (deg)."""
    e = quat.normalize(quat.multiply(q_est, quat.conjugate(q_true)))
    w = np.abs(e[:, 0])
    total = 2 * np.arccos(np.clip(w, 0, 1))
    heading = 2 * np.arctan(np.abs(e[:, 3] / np.maximum(w, 1e-12)))
    incl = 2 * np.arccos(np.clip(np.sqrt(e[:, 0] ** 2 + e[:, 3] ** 2), 0, 1))
    return np.degrees(total), np.degrees(heading), np.degrees(incl)


def phase_of(t: np.ndarray, frozen: np.ndarray) -> np.ndarray:
    out = np.full(len(t), 3)
    if frozen.any():
        first = t[np.argmax(frozen)]
        out[t < first] = 0
        last = np.where(frozen, t, -np.inf)
        last = np.maximum.accumulate(last)
        out[(~frozen) & (t - last <= 5.0) & (t >= first)] = 2
        out[frozen] = 1
    else:
        out[:] = 0
    return out


def rms(x):
    return float(np.sqrt(np.mean(x ** 2))) if x.size else float("nan")


def frozen_mask(t: np.ndarray, intervals) -> np.ndarray:
    m = np.zeros(len(t), bool)
    for a, b in intervals:
        m |= (t >= a) & (t <= b)
    return m


def run_pair(t, gyro, accel, cfg: FilterConfig):
    return run_filter(t, gyro, accel, cfg), run_filter(t, gyro, accel, cfg, smooth=True)


def rows_for(name, t, q_true, ok, frozen, outs):
    rows = []
    for mode, out in zip(("filter", "smoother"), outs):
        q_est, _ = align_yaw(out.q[ok], q_true[ok], t[ok])
        tot, head, inc = split_errors(q_est, q_true[ok])
        ph = phase_of(t[ok], frozen[ok])
        row = [name, mode, f"{rms(tot):.2f}", f"{rms(head):.2f}", f"{rms(inc):.2f}"]
        for p in range(len(PHASES)):
            sel = ph == p
            row.append(f"{rms(tot[sel]):.2f} ({100 * sel.mean():.0f} %)" if sel.any() else "-")
        rows.append((row, t[ok], tot, head, inc))
    return rows


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--data-dir", type=Path, default=_common.RIG_DATA)
    ap.add_argument("--sim-logs", type=int, default=12)
    ap.add_argument("--out", type=Path, default=Path(__file__).resolve().parent)
    ap.add_argument("--config", type=Path, default=None)
    args = ap.parse_args(argv)
    warm_up()
    cfg = load_filter_config(args.config or rig_params_file())
    cal = load_calibration()
    table, traces = [], []
    for ds in (1, 2, 3):
        imu, vicon = load_dataset(args.data_dir, ds)
        s = calibrated_samples(imu.t, imu.counts, cal)
        outs = run_pair(s.t, s.gyro, s.accel, cfg)
        q_true, ok = match_vicon(vicon, s.t)
        frozen = ~outs[0].gyro_used & ~np.any(np.abs(s.gyro) >= cfg.gyro_saturation, axis=1)
        rows = rows_for(f"dataset {ds}", s.t, q_true, ok, frozen, outs)
        table += [r[0] for r in rows]
        traces.append((f"dataset {ds}", rows, s.t, frozen))
        print(f"dataset {ds}: " + "; ".join(" ".join(r[0][1:5]) for r in rows), flush=True)
    head = ["log", "mode", "rotation RMSE [deg]", "heading part", "inclination part"] + [
        f"rotation RMSE {p} (share of samples)" for p in PHASES]
    real = _common.md_table(head, table)
    # simulator: with and without frozen episodes
    true_cal = simulator.TRUE_CALIBRATION
    sim_rows, summary = [], {"filter": [], "smoother": [], "filter_nofreeze": [], "smoother_nofreeze": []}
    gap_head = {"filter": [], "smoother": []}
    for seed in range(args.sim_logs):
        per = {}
        for episodes in (2, 0):
            log = simulator.simulate(seed=100 + seed, duration=60.0, frozen_gyro_episodes=episodes,
                                     frozen_gyro_seconds=1.0 + 0.25 * (seed % 8), vicon_dropouts=0, vicon_glitches=0)
            t = quantize_to_stamps(log.t_imu)
            s = calibrated_samples(log.t_imu, log.counts, true_cal)
            outs = run_pair(t, s.gyro, s.accel, cfg)
            frozen = frozen_mask(log.t_imu, log.frozen_intervals)
            ok = np.ones(len(t), bool)
            per[episodes] = rows_for(f"sim seed {100 + seed} ({episodes} gaps of {1.0 + 0.25 * (seed % 8):g} s)",
                                     t, log.q_true, ok, frozen if episodes else frozen_mask(log.t_imu, []), outs)
            if episodes:
                sim_frozen = frozen
        for r0 in per[2]:
            sim_rows.append(r0[0])
        for r0, r1 in zip(per[2], per[0]):
            mode = r0[0][1]
            summary[mode].append(float(r0[0][2]))
            summary[mode + "_nofreeze"].append(float(r1[0][2]))
            gap_head[mode].append(float(r0[0][3]))
        if seed < 2:
            traces.append((per[2][0][0][0], per[2], per[2][0][1], sim_frozen))
        print(f"sim {seed}: " + "; ".join(" ".join(r[0][1:5]) for r in per[2]) + " | without gaps "
              + "; ".join(" ".join(r[0][1:3]) for r in per[0]), flush=True)
    sim = _common.md_table(head, sim_rows)
    sim_summary = _common.md_table(
        ["mode", "mean rotation RMSE with 2 gaps [deg]", "its heading part", "same logs without gaps", "cost of the gaps"],
        [[m, f"{np.mean(summary[m]):.2f}", f"{np.mean(gap_head[m]):.2f}", f"{np.mean(summary[m + '_nofreeze']):.2f}",
          f"{np.mean(summary[m]) - np.mean(summary[m + '_nofreeze']):+.2f}"] for m in ("filter", "smoother")])
    figure(traces, args.out / "rig_breakdown.png")
    body = f"""## The rig: online filter against smoother, and the frozen-gyro gaps (`benchmarks/rig_breakdown.py`)

Command: `{_common.command_line()}`; code: {_common.code_state()}. Rig profile `config/penn_rig.yaml`; rotation
angle of the world-frame error, initial yaw aligned over the first second (as `evaluation.accuracy`), split into
its heading (about the world vertical) and inclination parts (BROAD's decomposition). Phases: before the first
frozen-gyro gap, inside gaps (the filter's frozen detector on the real logs, the simulator's intervals on the
simulated ones), the 5 s after a gap, later.

Datasets 1-3 (shipped calibration and profile: in-sample):

{real}

Simulator (`simulate(seed, duration=60, frozen_gyro_episodes=2, frozen_gyro_seconds=1-2.75)`, no Vicon faults,
the simulator's true calibration, truth at the IMU samples): the same logs with their two gaps and without them.

{sim}

{sim_summary}

Figure: `benchmarks/rig_breakdown.png` (error against time, total and heading, filter and smoother; gaps shaded).
"""
    (args.out / "rig_breakdown.md").write_text(body)
    print(body)
    return 0


def figure(traces, path):
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    fig, axes = plt.subplots(len(traces), 1, figsize=(14, 2.8 * len(traces)))
    for ax, (name, rows, t_all, frozen) in zip(axes, traces):
        for (row, t, tot, head, _inc), color in zip(rows, ("C0", "C2")):
            ax.plot(t, tot, lw=0.7, color=color, label=f"{row[1]} total ({row[2]})")
            ax.plot(t, head, lw=0.7, ls="--", color=color, label=f"{row[1]} heading ({row[3]})")
        ax.fill_between(t_all, 0, 1, where=frozen, color="r", alpha=0.2, transform=ax.get_xaxis_transform())
        ax.set_title(name + " (red: frozen gyro)")
        ax.set_ylabel("error [deg]")
        ax.legend(fontsize=7, ncol=4, loc="upper left")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
