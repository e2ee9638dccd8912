"""The seed's analysis plots (Problem 2 (e)) as PNG files, matplotlib Agg backend (no display)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from imu_replay_node.sensor.logs import ViconLog
from imu_replay_node.sensor import quaternion as quat
from ukf_orientation_node.offline.evaluation import align_yaw, match_vicon
from ukf_orientation_node.offline.results import BatchResult


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    return plt


def plot_result(result: BatchResult, vicon: ViconLog | None, out_dir: Path, name: str) -> list[Path]:
    """Write ``<name>_filter.png`` (q, omega, their covariance diagonals, gyro, Vicon quaternion)
    and, with Vicon, ``<name>_euler.png`` (roll, pitch, yaw against Vicon, initial yaw aligned)."""
    plt = _pyplot()
    out = result.output
    t = out.t - out.t[0]
    diag = np.diagonal(out.covariance, axis1=1, axis2=2)
    q_est = quat.canonical(out.q)
    q_vic, ok = (match_vicon(vicon, out.t) if vicon is not None else (None, None))
    paths = []

    fig, ax = plt.subplots(3, 2, figsize=(13, 10), sharex=True)
    labels = ("w", "x", "y", "z")
    for k in range(4):
        ax[0, 0].plot(t, q_est[:, k], label=f"q_{labels[k]} UKF")
    if q_vic is not None:
        qv = np.where(ok[:, None], quat.canonical(q_vic), np.nan)
        # same hemisphere as the estimate, for a readable comparison
        qv = np.where((np.sum(qv * q_est, axis=1) < 0)[:, None], -qv, qv)
        for k in range(4):
            ax[0, 0].plot(t, qv[:, k], "--", color=f"C{k}", alpha=0.7, label=f"q_{labels[k]} Vicon")
    ax[0, 0].set_title("quaternion mean (solid) and Vicon quaternion (dashed)")
    ax[0, 0].legend(ncol=4, fontsize=7)
    for k, lab in enumerate(("rot x", "rot y", "rot z")):
        ax[0, 1].semilogy(t, diag[:, k], label=lab)
    ax[0, 1].set_title("orientation covariance diagonal [rad^2] (body axes)")
    ax[0, 1].legend(fontsize=8)
    for k, lab in enumerate("xyz"):
        ax[1, 0].plot(t, out.omega[:, k], label=f"omega_{lab} UKF")
    ax[1, 0].set_title("angular velocity mean [rad/s]")
    ax[1, 0].legend(fontsize=8)
    for k, lab in enumerate("xyz"):
        ax[1, 1].semilogy(t, diag[:, 3 + k], label=f"omega_{lab}")
    ax[1, 1].set_title("angular velocity covariance diagonal [(rad/s)^2]")
    ax[1, 1].legend(fontsize=8)
    for k, lab in enumerate("xyz"):
        ax[2, 0].plot(t, result.gyro[:, k], label=f"gyro_{lab}")
    ax[2, 0].set_title("gyroscope readings [rad/s] (calibrated)")
    ax[2, 0].legend(fontsize=8)
    for k, lab in enumerate("xyz"):
        ax[2, 1].plot(t, result.accel[:, k], label=f"accel_{lab}")
    ax[2, 1].set_title("accelerometer readings [m/s^2] (calibrated, specific force)")
    ax[2, 1].legend(fontsize=8)
    for a in ax[-1]:
        a.set_xlabel("time since first IMU sample [s]")
    fig.tight_layout()
    p = out_dir / f"{name}_filter.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    paths.append(p)

    if q_vic is not None and ok.any():
        q_aligned, _ = align_yaw(out.q[ok], q_vic[ok], out.t[ok])
        # unwrapped for display (no +-180 deg jumps)
        est = np.degrees(np.unwrap(quat.to_euler_zyx(q_aligned), axis=0))
        ref = np.degrees(np.unwrap(quat.to_euler_zyx(q_vic[ok]), axis=0))
        fig, ax = plt.subplots(3, 1, figsize=(12, 8), sharex=True)
        for k, lab in enumerate(("roll", "pitch", "yaw")):
            ax[k].plot(t[ok], ref[:, k], "k", lw=1.2, label="Vicon")
            ax[k].plot(t[ok], est[:, k], "C3", lw=0.9, label="UKF (initial yaw aligned)")
            ax[k].set_ylabel(f"{lab} [deg]")
            ax[k].legend(fontsize=8, loc="upper right")
        ax[-1].set_xlabel("time since first IMU sample [s]")
        fig.tight_layout()
        p = out_dir / f"{name}_euler.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        paths.append(p)
    return paths
