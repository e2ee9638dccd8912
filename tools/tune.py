"""Reproducible tuning of the filter on both sensors, with held-out validation.

Usage::

    # the course rig's profile: leave-one-out over the Vicon logs
    python tools/tune.py --data-dir ../shared/data/hw2_p2 --dataset 1 --dataset 2 --dataset 3 \\
        [--target filter|smoother] [--write config/penn_rig.yaml] [--report tools/tuning.md]
    # the generic defaults (any MEMS IMU): folds of BROAD trials, stratified by motion type
    python tools/tune.py --broad ../shared/data/broad [--folds 3] [--write config/ukf.yaml] \\
        [--report tools/tuning_broad.md]

**BROAD** (``--broad``): the trials are split into folds by motion type (each type's trials dealt
round robin, so every fold holds slow and fast rotation, translation and disturbed trials). For each
fold, :func:`tune` on the other folds (objective: mean inclination RMSE online, the benchmark's
metric; a configuration is penalised for each training trial with fewer than 95 % of its samples
inside the inclination's 3-sigma bound, so the tuning cannot buy accuracy with an overconfident
covariance),
then the held-out fold is scored with that choice. The shipped defaults are :func:`tune` on all
trials, then step 3 below (their level); their held-out numbers are the folds'. Start:
:data:`BROAD_START`.

Procedure (all of it deterministic):

1. **Leave-one-out.** For each log L: calibrate with ``calibrate_imu``'s method on the *other*
   logs only, tune on the other logs only (step 2), then run on L with that calibration and that
   tuning and measure. These held-out numbers are the honest estimate for unseen logs.
2. **Tuning** = starting from :data:`RIG_START` (the generic defaults plus the board's known
   faults, physically motivated noise), coordinate descent in log space over the noise parameters (R, Q, the frozen-gyro
   pseudo-measurement and the accelerometer gates): each round tries every parameter at
   x/4, x/2, 2x, 4x (gates: a few fixed values) and keeps any change that lowers the objective,
   the mean rotation-angle RMSE (initial yaw aligned) over the training logs; three rounds.
   ``--sim-logs N`` adds N simulated logs of the rig to every training set (:func:`rig_objective`).
   It is off by default, because it generalised worse (``benchmarks/estimator_round2.md``). Either way,
   each fold's tuning is also scored on simulated logs that none of the folds trained on
   (:data:`HELD_OUT_SIM_SEED`).
3. **Covariance level** (:func:`calibrate_levels`): the noise values' common level does not move
   the estimate (``FilterConfig.noise_scaled``: every gain stays) but sets the covariance, so it
   is chosen for honesty after the accuracy tuning: the level that brings the mean NEES to its
   expected value (3: the 3-dof rotation error), then, at that level, the smoother's
   ``smoother_noise_scale`` the same way from the smoothed NEES. The NEES comes from
   out-of-sample errors (:func:`unseen_nees`): for a held-out log, each training log run with the
   tuning of the other training log (nested leave-one-out); for the shipped values, the
   leave-one-out runs of step 1.
4. **Shipped values** = steps 2-3 on all logs (the calibration shipped is ``calibrate_imu`` on all
   logs too). ``--write`` rewrites those keys of the given parameters file in place.

**Covariance level of the generic defaults** (``--broad DIR --levels``): step 3 alone, on the
shipped ``config/ukf.yaml`` (whose accuracy values come from the BROAD tuning above and
``benchmarks/broad.py --cv``), with the inclination's NEES (2 dof: 2 expected), chosen on each
fold's other folds and reported on the held-out fold; ``--write`` applies the all-trial choice.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path
from collections.abc import Callable, Sequence

import numpy as np

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ukf_orientation_node.offline.calibrate import align_log, fit_calibration  # noqa: E402
from imu_replay_node.sensor.calibration import ImuCalibration, calibrated_samples  # noqa: E402
from imu_replay_node.sensor.logs import ImuLog, ViconLog, load_dataset  # noqa: E402
from ukf_orientation_node.offline.batch import self_calibrate_gyro_scale  # noqa: E402
from imu_replay_node.sensor.logs import SiLog, load_broad_log  # noqa: E402
from imu_replay_node.sensor import quaternion as quat  # noqa: E402
from ukf_orientation_node.offline.evaluation import (Accuracy, accuracy, benchmark_errors, broad_folds,  # noqa: E402
                                             consistency, inclination_consistency, simulated_scores,
                                             truth_rotation_rmse)
from imu_replay_node.sensor.simulator import SimulatedRun, varied_runs  # noqa: E402
from ukf_orientation_node.core.profiles import load_filter_config  # noqa: E402
from ukf_orientation_node.core.ukf import FilterConfig, run_filter, run_filters  # noqa: E402

#: (name, how to read it from a config, how to write it back) of each tuned scalar.
VECTOR_KNOBS = {
    "orientation_process_noise": ("process_noise", slice(0, 3)),
    "rate_process_noise": ("process_noise", slice(3, 6)),
    "accel_noise": ("measurement_noise", slice(0, 3)),
    "gyro_noise": ("measurement_noise", slice(3, 6)),
}
SCALAR_KNOBS = ("frozen_gyro_pseudo_std",)
GATE_VALUES = {"accel_norm_gate": (math.inf, 4.0, 2.0, 1.0), "accel_mahalanobis_gate": (math.inf, 50.0, 20.0, 10.0)}
FACTORS = (0.25, 0.5, 2.0, 4.0)
#: Knobs of the rig tuning: multiplicative (VECTOR_KNOBS, scalars) or a fixed candidate list.
RIG_KNOBS = list(VECTOR_KNOBS) + list(SCALAR_KNOBS) + list(GATE_VALUES)
#: Knobs of the generic (BROAD) tuning and their candidates: a factor list or fixed values.
BROAD_KNOBS: dict[str, tuple[float, ...]] = {
    "accel_lowpass_noise": (0.5, 2.0), "orientation_process_noise": (0.5, 2.0), "rate_process_noise": (0.25, 4.0),
    "gyro_noise": (0.5, 2.0),
}
BROAD_CHOICES: dict[str, tuple[float, ...]] = {"accel_lowpass_seconds": (0.0, 1.0, 2.0, 3.0)}
#: Fewest training samples inside the 3-sigma bound before the objective is penalised.
MIN_INSIDE_3SIGMA = 0.95
#: The starting point on the course rig: the generic defaults plus what is known of the board
#: itself (its gyro sticks for seconds with one count of flicker, clips at 5.75 rad/s), noise
#: densities from first principles at its 100 Hz (accelerometer 5 (m/s^2)^2 per sample, about
#: 0.2 g of hand acceleration; gyroscope 0.01 (rad/s)^2 per sample, a little above the calibration
#: residual), the frozen-gyro pseudo measurement's std for a hand's mean rate (0.3 rad/s), the
#: physical process noise of the first version (1e-5 rad^2/s, 10 (rad/s)^2/s), the gyro-bias state
#: and rest detection on, and no accelerometer low-pass (the board's gyro clips and freezes); P0,
#: the bias noise and the rest pseudo measurement physical too (a tilt known to 13 deg, a bias to
#: 0.01 rad/s), not the generic defaults' (whose level is BROAD's, step 3). Every setting the tuning
#: does not choose is the rig profile's (``test_tuning``: its frozen-gyro still rule, input ranges, and
#: round two's extensions off, as ``config/penn_rig.yaml`` has them), so the leave-one-out scores the
#: profile's structure.
RIG_START = FilterConfig(measurement_noise=(0.05,) * 3 + (1e-4,) * 3, frozen_gyro_samples=10,
                         frozen_gyro_tolerance=0.025, frozen_accel_motion=0.3, frozen_gyro_pseudo_std=0.3,
                         gyro_saturation=5.5, process_noise=(1e-5,) * 3 + (10.0,) * 3, accel_lowpass_seconds=0.0,
                         gyro_bias_estimation=True, rest_seconds=1.5, initial_covariance=(0.05, 0.05, 1e-6, 0.1, 0.1, 0.1),
                         gyro_bias_noise=1e-8, initial_gyro_bias_std=0.01, rest_rate_std=0.01, smoother_noise_scale=1.0,
                         frozen_gyro_still_samples=15, accel_lowpass_estimate_frame=False, rate_orientation_noise=0.0,
                         smoother_accel_lowpass_seconds=0.0, smoother_zero_phase_seconds=0.0,
                         max_angular_rate=20.0, max_acceleration=80.0)
ROUNDS = 3
#: Mean NEES of an honest covariance: the rig's 3-dof rotation error (initial yaw aligned) and
#: BROAD's 2-dof inclination error (a 6-D filter has no heading to be honest about).
NEES_EXPECTED_RIG, NEES_EXPECTED_BROAD = 3.0, 2.0


def get_knob(cfg: FilterConfig, name: str) -> float:
    if name in VECTOR_KNOBS:
        field, sl = VECTOR_KNOBS[name]
        return float(getattr(cfg, field)[sl][0])
    return float(getattr(cfg, name))


def set_knob(cfg: FilterConfig, name: str, value: float) -> FilterConfig:
    if name in VECTOR_KNOBS:
        field, sl = VECTOR_KNOBS[name]
        v = list(getattr(cfg, field))
        v[sl] = [value] * 3
        return cfg.replace(**{field: tuple(v)})
    return cfg.replace(**{name: value})


@dataclass
class Log:
    name: str
    imu: ImuLog
    vicon: ViconLog


#: Simulated logs scored held out (seeds from ``HELD_OUT_SIM_SEED``), and the first seed of those that
#: ``--sim-logs`` adds to every training set (off by default: it generalised worse,
#: ``benchmarks/estimator_round2.md``).
SIM_LOGS, SIM_SEED, HELD_OUT_SIM_SEED = 8, 300, 400


def run(cfg: FilterConfig, cal: ImuCalibration, log: Log, smooth: bool):
    s = calibrated_samples(log.imu.t, log.imu.counts, cal)
    return run_filter(s.t, s.gyro, s.accel, cfg, smooth=smooth)


def log_scores(cfgs: Sequence[FilterConfig], cal: ImuCalibration, logs: Sequence[Log], smooth: bool,
               sims: Sequence[SimulatedRun] = ()) -> np.ndarray:
    """Rotation-angle RMSE (deg, initial yaw aligned) of each configuration (rows) on each of ``logs``
    (with calibration ``cal``, against Vicon), then each of ``sims`` (against their truth) (columns);
    all configurations in one ``run_filters`` call per log, in parallel over numba's threads."""
    scores = np.empty((len(cfgs), len(logs) + len(sims)))
    for j, log in enumerate(logs):
        s = calibrated_samples(log.imu.t, log.imu.counts, cal)
        outs = run_filters(s.t, s.gyro, s.accel, cfgs, smooth=smooth)
        scores[:, j] = [accuracy(out.q, log.imu.t, log.vicon).rotation_rmse for out in outs]
    for j, sim in enumerate(sims, start=len(logs)):
        outs = run_filters(sim.t, sim.gyro, sim.accel, cfgs, smooth=smooth)
        scores[:, j] = [truth_rotation_rmse(out.q, sim.q_true, sim.t) for out in outs]
    return scores


def objectives(cfgs: Sequence[FilterConfig], cal: ImuCalibration, logs: Sequence[Log], smooth: bool) -> list[float]:
    """Mean rotation-angle RMSE (deg) over the Vicon ``logs`` of each configuration."""
    return list(log_scores(cfgs, cal, logs, smooth).mean(axis=1))


Objective = Callable[[Sequence[FilterConfig]], list[float]]


#: Share of the rig objective that the simulated logs carry together; the Vicon logs carry the rest.
SIM_WEIGHT = 0.5


def rig_objective(cal: ImuCalibration, logs: Sequence[Log], smooth: bool, sims: Sequence[SimulatedRun] = (),
                  reference: FilterConfig | None = None) -> Objective:
    """The rig tuning's objective (step 2), lower is better.

    Without ``sims``: :func:`objectives`, the mean rotation RMSE (deg) over the Vicon logs. With them,
    each log's RMSE relative to ``reference``'s on it (default :data:`RIG_START`), the Vicon logs' mean
    and the simulated logs' mean weighted ``1 - SIM_WEIGHT : SIM_WEIGHT``: the simulated logs' errors
    are several times the Vicon logs' (their freezes fall in fast turns, their gyro scale is off by
    2 %), so in degrees or by their number they would outvote the real board.
    """
    if not sims:
        return lambda cfgs: objectives(cfgs, cal, logs, smooth)
    base = log_scores([RIG_START if reference is None else reference], cal, logs, smooth, sims)[0]
    weights = np.r_[np.full(len(logs), (1.0 - SIM_WEIGHT) / len(logs)), np.full(len(sims), SIM_WEIGHT / len(sims))]
    return lambda cfgs: list((log_scores(cfgs, cal, logs, smooth, sims) / base) @ weights)


def rig_candidates(name: str, x0: float) -> list[float]:
    return list(GATE_VALUES[name]) if name in GATE_VALUES else [x0 * f for f in FACTORS]


def broad_candidates(name: str, x0: float) -> list[float]:
    return list(BROAD_CHOICES[name]) if name in BROAD_CHOICES else [x0 * f for f in BROAD_KNOBS[name]]


def tune(start: FilterConfig, objective: Objective, knobs: Sequence[str] = RIG_KNOBS,
         candidates: Callable[[str, float], list[float]] = rig_candidates, rounds: int = ROUNDS,
         verbose: bool = False) -> tuple[FilterConfig, float]:
    """Coordinate descent (step 2 of the module docstring) of ``objective`` (scores of a list of
    configurations, lower is better). A knob's candidates differ from the current configuration in
    that knob only, so they are scored together; they are then accepted in order, as if tried one
    by one."""
    best_cfg, best = start, objective([start])[0]
    for rnd in range(rounds):
        improved = False
        for name in knobs:
            x0 = get_knob(best_cfg, name)
            values = [x for x in candidates(name, x0) if x != x0]
            cfgs = [set_knob(best_cfg, name, x) for x in values]
            for x, cfg, score in zip(values, cfgs, objective(cfgs)):
                if score < best - 1e-3:
                    best_cfg, best, improved = cfg, score, True
                    if verbose:
                        print(f"    round {rnd + 1}: {name} = {x:.4g} -> objective {best:.3f}", flush=True)
        if not improved:
            break
    return best_cfg, best


#: ``nees_of(level, smoother_scale, smooth)``: a mean NEES with every noise variance times
#: ``level`` and the smoother's ``smoother_noise_scale`` = ``smoother_scale``.
NeesOf = Callable[[float, float, bool], float]


def covariance_level(nees: float, expected: float) -> float:
    """The :meth:`~FilterConfig.noise_scaled` factor that brings a mean NEES measured at factor 1
    to ``expected`` (the covariance scales with the factor while the estimate stays, so the NEES
    scales as its inverse), to two significant digits."""
    return float(f"{nees / expected:.2g}")


def at_level(cfg: FilterConfig, level: float, smoother_scale: float) -> FilterConfig:
    """``cfg`` with every noise variance times ``level`` and the smoother's own scale."""
    return cfg.noise_scaled(level).replace(smoother_noise_scale=smoother_scale)


def calibrate_levels(cfg: FilterConfig, nees_of: NeesOf, expected: float) -> tuple[FilterConfig, float]:
    """Step 3: the noise level from the online mean NEES at level 1, then at that level the
    smoother's ``smoother_noise_scale`` from the smoothed mean NEES (at scale 1). Returns ``cfg``
    at both, and the level."""
    level = covariance_level(nees_of(1.0, 1.0, False), expected)
    return at_level(cfg, level, covariance_level(nees_of(level, 1.0, True), expected)), level


#: (configuration tuned and calibration fitted without the log, the log): an out-of-sample run.
Unseen = tuple[FilterConfig, ImuCalibration, Log]


def unseen_nees(unseen: Sequence[Unseen]) -> NeesOf:
    """The rig's NEES for step 3, from out-of-sample errors: configurations tuned and calibrated
    **without** each log, at the level asked about, run on it (mean over the logs of each log's
    mean 3-dof NEES, ``evaluation.consistency``). On the logs a configuration was tuned on its
    errors are smaller than on an unseen log, so their NEES would set too small a covariance."""
    def nees(level: float, smoother_scale: float, smooth: bool) -> float:
        return float(np.mean([
            consistency(out.q, out.covariance, log.imu.t, log.vicon)[1] for c, cal, log in unseen
            for out in [run(at_level(c, level, smoother_scale), cal, log, smooth)]]))
    return nees


def calibrate_on(logs_by_name: dict, names: Sequence[str], aligned: dict) -> ImuCalibration:
    return fit_calibration([aligned[n] for n in names]).calibration


def describe(cfg: FilterConfig, knobs: Sequence[str] = RIG_KNOBS) -> str:
    return ", ".join(f"{k} {get_knob(cfg, k):.3g}" for k in knobs) + \
        f", smoother_noise_scale {cfg.smoother_noise_scale:.2g}"


def _yaml_float(v: float) -> str:
    """A float (4 significant digits) that both PyYAML (YAML 1.1: ``1e-05`` would be a string) and
    ROS's parser read as a double (``10`` would be an integer): always a mantissa with a decimal point."""
    if v == math.inf:
        return ".inf"
    mantissa, _, exponent = f"{v:.4g}".partition("e")
    if "." not in mantissa:
        mantissa += ".0"
    return mantissa + (f"e{exponent}" if exponent else "")


#: What noise_scaled changes, written with the level.
LEVEL_KEYS = ("initial_covariance", "initial_gyro_bias_std", "process_noise", "measurement_noise", "gyro_bias_noise",
              "accel_lowpass_noise", "mag_heading_noise", "rest_rate_std", "frozen_gyro_pseudo_std",
              "rate_orientation_noise", "heading_process_noise", "smoother_accel_lowpass_noise", "smoother_zero_phase_noise",
              "smoother_noise_scale")
RIG_KEYS = tuple(dict.fromkeys(("process_noise", "measurement_noise", "frozen_gyro_pseudo_std", "accel_norm_gate",
                                "accel_mahalanobis_gate") + LEVEL_KEYS))
BROAD_KEYS = tuple(dict.fromkeys(("process_noise", "measurement_noise", "accel_lowpass_seconds", "accel_lowpass_noise",
                                  "gyro_bias_noise", "rest_rate_std") + LEVEL_KEYS))


def write_params(path: Path, cfg: FilterConfig, keys: Sequence[str] = RIG_KEYS) -> None:
    """Rewrite the tuned keys of a ROS parameters file, keeping its comments and other keys."""
    text = path.read_text()
    for key in keys:
        value = getattr(cfg, key)
        # floats with a decimal point: ROS's YAML parser types 10 as an integer and rejects mixed lists
        if isinstance(value, tuple):
            rendered = "[" + ", ".join(_yaml_float(v) for v in value) + "]"
        else:
            rendered = _yaml_float(value)
        text, n = re.subn(rf"(?m)^(\s*{key}:).*$", rf"\1 {rendered}", text)
        if n != 1:
            raise SystemExit(f"{path}: expected exactly one '{key}:' line, found {n}")
    path.write_text(text)


# -- the generic defaults: folds of BROAD trials ----------------------------------------------------------
#: The generic starting point: the parameter table's defaults with the estimator's extensions on
#: (gyro-bias state, rest detection, inertial-frame low-pass of the accelerometer).
BROAD_START = FilterConfig(gyro_bias_estimation=True, rest_seconds=1.5, accel_lowpass_seconds=1.0)


def broad_scores(cfgs: Sequence[FilterConfig], trials: Sequence[SiLog]) -> tuple[np.ndarray, np.ndarray]:
    """Per configuration and trial: the online inclination RMSE (deg, BROAD's metric) and the
    fraction of scored samples inside the inclination's 3-sigma bound."""
    rmse, inside = np.empty((len(cfgs), len(trials))), np.empty((len(cfgs), len(trials)))
    for j, log in enumerate(trials):
        for i, out in enumerate(run_filters(log.t, log.gyro, log.accel, cfgs)):
            rmse[i, j] = benchmark_errors(quat.normalize(out.q), log.truth, log.movement).inclination_rmse
            inside[i, j] = inclination_consistency(out.q, out.covariance, log.truth, log.movement)[0]
    return rmse, inside


def broad_objective(trials: Sequence[SiLog]) -> Objective:
    """Mean inclination RMSE, plus 0.1 deg per percent of samples by which a trial's fraction
    inside the 3-sigma bound falls short of :data:`MIN_INSIDE_3SIGMA` (mean over the trials: the
    covariance must be honest on every kind of motion, not only on average)."""
    def objective(cfgs: Sequence[FilterConfig]) -> list[float]:
        rmse, inside = broad_scores(cfgs, trials)
        shortfall = np.maximum(MIN_INSIDE_3SIGMA - inside, 0.0).mean(axis=1)
        return list(rmse.mean(axis=1) + 10.0 * shortfall)
    return objective


def broad_consistency(cfg: FilterConfig, trials: Sequence[SiLog], smooth: bool) -> tuple[np.ndarray, np.ndarray]:
    """Per trial: fraction of scored samples inside the inclination's 3-sigma bound, mean NEES."""
    rows = [inclination_consistency(out.q, out.covariance, log.truth, log.movement)
            for log in trials for out in [run_filter(log.t, log.gyro, log.accel, cfg, smooth=smooth)]]
    return np.array([r[0] for r in rows]), np.array([r[1] for r in rows])


def broad_nees(cfg: FilterConfig, trials: Sequence[SiLog]) -> NeesOf:
    """Mean 2-dof inclination NEES of ``cfg`` at the level asked about, pooled over the scored
    samples of ``trials``."""
    weights = [float(np.sum(log.movement)) for log in trials]
    return lambda level, scale, smooth: float(np.average(
        broad_consistency(at_level(cfg, level, scale), trials, smooth)[1], weights=weights))


def load_broad(data_dir: Path) -> tuple[list[str], list[SiLog]] | None:
    files = sorted(Path(data_dir).glob("*.mat"))
    if not files:
        print(f"tune.py: error: no BROAD trials (*.mat) in {data_dir}", file=sys.stderr)
        return None
    return [f.stem for f in files], [load_broad_log(f) for f in files]


def levels_broad(data_dir: Path, k: int, params: Path, report: Path | None, write: Path | None) -> int:
    """Step 3 alone on the generic defaults in ``params``: per fold on the other folds, held out."""
    loaded = load_broad(data_dir)
    if loaded is None:
        return 2
    names, trials = loaded
    base = load_filter_config(params)
    folds = broad_folds(names, k)
    weights = np.array([float(np.sum(log.movement)) for log in trials])
    held = {mode: (np.empty(len(trials)), np.empty(len(trials))) for mode in ("online", "smoothed")}
    chosen = []
    for f in range(k):
        train = [t for t, g in zip(trials, folds) if g != f]
        test = [i for i, g in enumerate(folds) if g == f]
        cfg, level = calibrate_levels(base, broad_nees(base, train), NEES_EXPECTED_BROAD)
        chosen.append(f"level {level:.2g}, smoother_noise_scale {cfg.smoother_noise_scale:.2g}")
        for mode, smooth in (("online", False), ("smoothed", True)):
            inside, nees = broad_consistency(cfg, [trials[i] for i in test], smooth)
            held[mode][0][test], held[mode][1][test] = inside, nees
        print(f"fold {f + 1}/{k}: {chosen[-1]}; held out " + "; ".join(
            f"{m} {100 * np.average(h[0][test], weights=weights[test]):.1f} % inside, NEES "
            f"{np.average(h[1][test], weights=weights[test]):.2f}" for m, h in held.items()), flush=True)
    pooled = {m: (float(np.average(h[0], weights=weights)), float(np.average(h[1], weights=weights)))
              for m, h in held.items()}
    print("held out, pooled: " + "; ".join(f"{m} {100 * i:.1f} % inside 3-sigma, mean NEES {d:.2f}"
                                           for m, (i, d) in pooled.items()))
    final, level = calibrate_levels(base, broad_nees(base, trials), NEES_EXPECTED_BROAD)
    print(f"all trials: level {level:.2g} of {params}, smoother_noise_scale {final.smoother_noise_scale:.2g}")
    if report:
        lines = [f"Covariance level of the generic defaults ({params.name}): {k} folds of the BROAD trials (by motion "
                 "type); the noise level and the smoother's scale that bring the other folds' pooled inclination "
                 "NEES to 2 (2 dof), scored on the held-out fold (`tools/tune.py --broad DIR --levels`).", "",
                 "| trial | fold | online inside 3-sigma | online NEES | smoothed inside 3-sigma | smoothed NEES |",
                 "|---|---|---|---|---|---|"]
        lines += [f"| {n} | {g + 1} | {100 * held['online'][0][i]:.1f} % | {held['online'][1][i]:.2f} | "
                  f"{100 * held['smoothed'][0][i]:.1f} % | {held['smoothed'][1][i]:.2f} |"
                  for i, (n, g) in enumerate(zip(names, folds))]
        lines += [f"| **pooled** | | **{100 * pooled['online'][0]:.1f} %** | **{pooled['online'][1]:.2f}** | "
                  f"**{100 * pooled['smoothed'][0]:.1f} %** | **{pooled['smoothed'][1]:.2f}** |", ""]
        lines += [f"- fold {f + 1}: {c}" for f, c in enumerate(chosen)]
        lines += ["", f"Shipped (all trials): level {level:.2g} of the previous values, smoother_noise_scale "
                  f"{final.smoother_noise_scale:.2g}", ""]
        report.write_text("\n".join(lines))
    if write:
        write_params(write, final, LEVEL_KEYS)
        print(f"wrote {write}")
    return 0


def tune_broad(data_dir: Path, k: int, report: Path | None, write: Path | None) -> int:
    loaded = load_broad(data_dir)
    if loaded is None:
        return 2
    names, trials = loaded
    folds = broad_folds(names, k)
    knobs = list(BROAD_CHOICES) + list(BROAD_KNOBS)
    held_rmse, held_inside, chosen = np.empty(len(trials)), np.empty(len(trials)), []
    for f in range(k):
        train = [t for t, g in zip(trials, folds) if g != f]
        cfg, train_score = tune(BROAD_START, broad_objective(train), knobs, broad_candidates, rounds=2)
        test = [i for i, g in enumerate(folds) if g == f]
        rmse, inside = broad_scores([cfg], [trials[i] for i in test])
        held_rmse[test], held_inside[test] = rmse[0], inside[0]
        chosen.append(describe(cfg, knobs))
        print(f"fold {f + 1}/{k} (held out {', '.join(names[i] for i in test)}): held-out {rmse.mean():.3f} deg, "
              f"{100 * inside.mean():.1f} % inside 3-sigma; train objective {train_score:.3f}; {chosen[-1]}",
              flush=True)
    print(f"held-out mean inclination RMSE {held_rmse.mean():.3f} deg, {100 * held_inside.mean():.1f} % inside 3-sigma")
    final, score = tune(BROAD_START, broad_objective(trials), knobs, broad_candidates, rounds=2, verbose=True)
    final, _ = calibrate_levels(final, broad_nees(final, trials), NEES_EXPECTED_BROAD)
    print(f"all trials: objective {score:.3f} with {describe(final, knobs)}")
    if report:
        lines = [f"Generic defaults: {k} folds of the BROAD trials (by motion type); tuned on the other folds "
                 "(online inclination RMSE, penalised below 95 % inside 3-sigma), scored on the held-out fold.", "",
                 "| trial | fold | held-out inclination RMSE [deg] | inside 3-sigma |", "|---|---|---|---|"]
        lines += [f"| {n} | {g + 1} | {r:.2f} | {100 * i:.1f} % |"
                  for n, g, r, i in zip(names, folds, held_rmse, held_inside)]
        lines += [f"| **mean** | | **{held_rmse.mean():.3f}** | {100 * held_inside.mean():.1f} % |", ""]
        lines += [f"- fold {f + 1}: {c}" for f, c in enumerate(chosen)]
        lines += ["", f"Shipped (tuned on all trials, objective {score:.3f} in-sample): {describe(final, knobs)}", ""]
        report.write_text("\n".join(lines))
    if write:
        write_params(write, final, BROAD_KEYS)
        print(f"wrote {write}")
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--broad", type=Path, help="tune the generic defaults on the BROAD trials in this folder")
    parser.add_argument("--folds", type=int, default=3, help="BROAD folds (default 3)")
    parser.add_argument("--levels", action="store_true",
                        help="with --broad: only the covariance level of the generic defaults (--params)")
    parser.add_argument("--params", type=Path, default=REPO / "config" / "ukf.yaml",
                        help="with --levels: the parameters file whose level is calibrated (default config/ukf.yaml)")
    parser.add_argument("--data-dir", type=Path)
    parser.add_argument("--dataset", action="append")
    parser.add_argument("--target", choices=("filter", "smoother"), default="filter",
                        help="tune the online filter or the offline smoother (default: filter)")
    parser.add_argument("--write", type=Path, help="parameters file whose tuned keys are rewritten")
    parser.add_argument("--report", type=Path, help="write the leave-one-out table (markdown) here")
    parser.add_argument("--sim-logs", type=int, default=0,
                        help="simulated logs of the rig added to every training set (default 0: the Vicon logs only)")
    parser.add_argument("--self-calibrate", action="store_true",
                        help="self-calibrate the gyro scale on each held-out log, as estimate_rot does")
    args = parser.parse_args(argv)
    if args.broad:
        if args.levels:
            return levels_broad(args.broad, args.folds, args.params, args.report, args.write)
        return tune_broad(args.broad, args.folds, args.report, args.write)
    if not (args.data_dir and args.dataset):
        parser.error("give --broad DIR, or --data-dir DIR with --dataset N (repeatable)")
    smooth = args.target == "smoother"
    logs = {}
    aligned = {}
    for n in args.dataset:
        imu, vicon = load_dataset(args.data_dir, n)
        logs[n] = Log(f"dataset {n}", imu, vicon)
        aligned[n] = align_log(imu, vicon, name=f"dataset {n}")
    if args.sim_logs < 0:
        parser.error(f"--sim-logs: expected a count >= 0, got {args.sim_logs}")
    sims = varied_runs(args.sim_logs, SIM_SEED)
    held_out_sims = varied_runs(SIM_LOGS, HELD_OUT_SIM_SEED)
    start = RIG_START           # the documented starting point; never the shipped (all-log) tuning
    rows = []
    print(f"leave-one-out ({args.target}, {len(sims)} simulated logs in every training set):", flush=True)
    def tuned_without(names: Sequence[str], held: str) -> tuple[Unseen, float]:
        """Steps 1-2 on ``names`` (calibration, tuning) for a run on the log ``held``; and the
        training objective."""
        cal = calibrate_on(logs, names, aligned)
        train = [logs[n] for n in names]
        cfg, _ = tune(start, rig_objective(cal, train, smooth, sims))
        return (cfg, cal, logs[held]), objectives([cfg], cal, train, smooth)[0]

    outer: list[Unseen] = []
    sim_rows: list[tuple[str, tuple[float, float, float]]] = []
    for held in args.dataset:
        train = [n for n in args.dataset if n != held]
        run_on_held, train_score = tuned_without(train, held)
        outer.append(run_on_held)
        cfg, cal, _ = run_on_held
        # step 3 from the training logs' out-of-sample errors: each tuned without it (nested)
        inner = [tuned_without([n for n in train if n != t], t)[0] for t in train]
        cfg, _ = calibrate_levels(cfg, unseen_nees(inner), NEES_EXPECTED_RIG)
        # what estimate_rot does on an unseen log: adapt the gyro scale to it (no Vicon involved)
        held_cal = self_calibrate_gyro_scale(logs[held].imu, cal, cfg) if args.self_calibrate else cal
        for mode in (False, True):          # the tuned configuration, filtered and smoothed
            out = run(cfg, held_cal, logs[held], mode)
            acc: Accuracy = accuracy(out.q, logs[held].imu.t, logs[held].vicon)
            inside, nees = consistency(out.q, out.covariance, logs[held].imu.t, logs[held].vicon)
            rows.append((held, "smoother" if mode else "filter", acc, inside, nees, train_score))
            print(f"  held out {held}, {rows[-1][1]}: rotation {acc.rotation_rmse:.2f} deg (roll {acc.roll_rmse:.2f}, "
                  f"pitch {acc.pitch_rmse:.2f}, yaw {acc.yaw_rmse:.2f}); within 3-sigma {100 * inside:.1f} %, "
                  f"mean NEES {nees:.2f}; train {train_score:.2f} deg; {describe(cfg)}", flush=True)
            sim_rows.append((rows[-1][1], simulated_scores(cfg, held_out_sims, mode)))
    means = {m: float(np.mean([r[2].rotation_rmse for r in rows if r[1] == m])) for m in ("filter", "smoother")}
    print("  mean held-out rotation RMSE: " + ", ".join(f"{m} {v:.2f} deg" for m, v in means.items()))
    # the same tunings on simulated logs none of them saw (other seeds); each fold's mean, then the folds' mean
    sim_lines = [f"{mode}: {np.mean([r[1][0] for r in sel]):.2f} deg, {100 * np.mean([r[1][1] for r in sel]):.1f} % "
                 f"inside 3-sigma, mean NEES {np.mean([r[1][2] for r in sel]):.2f}"
                 for mode in ("filter", "smoother") for sel in [[r for r in sim_rows if r[0] == mode]]]
    sim_seeds = f"seeds {HELD_OUT_SIM_SEED}-{HELD_OUT_SIM_SEED + SIM_LOGS - 1}"
    print(f"  held-out simulated logs ({sim_seeds}), mean over the folds' tunings: " + "; ".join(sim_lines))
    cal_all = calibrate_on(logs, args.dataset, aligned)
    final, _ = tune(start, rig_objective(cal_all, list(logs.values()), smooth, sims), verbose=True)
    score = objectives([final], cal_all, list(logs.values()), smooth)[0]
    final, _ = calibrate_levels(final, unseen_nees(outer), NEES_EXPECTED_RIG)   # from the held-out runs
    print(f"all logs: {score:.2f} deg with {describe(final)}")
    if args.report:
        lines = [f"Leave-one-out: calibration and tuning ({args.target} objective) on the other logs"
                 + (f" and {len(sims)} simulated logs (seeds {SIM_SEED}-{SIM_SEED + len(sims) - 1})" if sims else "")
                 + ", run on the held-out log" + (" after self-calibrating its gyro scale" if args.self_calibrate else "")
                 + "; initial yaw aligned.", "",
                 "| held-out log | mode | rotation RMSE [deg] | roll [deg] | pitch [deg] | yaw [deg] | within 3-sigma "
                 "| mean NEES | train RMSE [deg] |", "|---|---|---|---|---|---|---|---|---|"]
        for held, mode, acc, inside, nees, train_score in rows:
            lines.append(f"| {held} | {mode} | {acc.rotation_rmse:.2f} | {acc.roll_rmse:.2f} | {acc.pitch_rmse:.2f} | "
                         f"{acc.yaw_rmse:.2f} | {100 * inside:.1f} % | {nees:.2f} | {train_score:.2f} |")
        for mode in ("filter", "smoother"):
            sel = [r for r in rows if r[1] == mode]
            lines.append(f"| **mean** | {mode} | **{means[mode]:.2f}** | {np.mean([r[2].roll_rmse for r in sel]):.2f} | "
                         f"{np.mean([r[2].pitch_rmse for r in sel]):.2f} | {np.mean([r[2].yaw_rmse for r in sel]):.2f} | "
                         f"{100 * np.mean([r[3] for r in sel]):.1f} % | {np.mean([r[4] for r in sel]):.2f} | |")
        lines += ["", f"The folds' tunings on {SIM_LOGS} simulated logs none of them saw ({sim_seeds}, nominal "
                  f"calibration{', not self-calibrated' if args.self_calibrate else ''}), mean over the folds: "
                  + "; ".join(sim_lines) + "."]
        lines += ["", f"All logs{' and the simulated ones' if sims else ''} (what --write writes; {score:.2f} deg "
                  f"in-sample): {describe(final)}", ""]
        args.report.write_text("\n".join(lines))
    if args.write:
        write_params(args.write, final)
        print(f"wrote {args.write}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
