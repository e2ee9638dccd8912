"""Sensor model of the rig: raw 10-bit ADC counts to SI units, per axis.

The seed's formula, per axis ``i``::

    value_i = (raw_i - bias_i) * 3300 mV / (1023 * sensitivity_i)

* accelerometer: ``sensitivity`` in mV/g, value in g, times ``G_PER_UNIT`` = 9.81 m/s^2;
  the result is the *specific force* in the body frame (+9.81 on z when the board lies level,
  REP 145), in m/s^2.
* gyroscope: ``sensitivity`` in mV/(rad/s), value in rad/s, body axes x, y, z.

Sign flips are carried by the sign of the sensitivity: Ax and Ay read flipped on this board, so
their sensitivities are negative. The gyro rows of the log are ordered ``[Wz, Wx, Wy]``; every
parameter here is in body axis order ``x, y, z`` and the reordering happens only in
:meth:`ImuCalibration.gyro`.
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import yaml

from imu_replay_node.common.errors import ParameterError, replace_text
from imu_replay_node.common.config_files import config_dir, read_node_parameters
from imu_replay_node.sensor.stamps import quantize_to_stamps

#: ADC reference voltage (mV) and full-scale count of the 10-bit converter.
ADC_REFERENCE_MV = 3300.0
ADC_FULL_SCALE = 1023.0
#: The 'g' of the accelerometer's mV/g sensitivity, m/s^2 (the seed's value).
G_PER_UNIT = 9.81
#: Columns of the raw log holding accel x, y, z and gyro x, y, z (rows are [Ax Ay Az Wz Wx Wy]).
ACCEL_COLUMNS = (0, 1, 2)
GYRO_COLUMNS = (4, 5, 3)
#: Node whose ROS parameters hold the calibration in ``config/calibration.yaml``.
CALIBRATION_NODE = "imu_replay_node"
PARAMETER_NAMES = ("accel_bias", "accel_sensitivity", "gyro_bias", "gyro_sensitivity")

_COUNTS_TO_MV = ADC_REFERENCE_MV / ADC_FULL_SCALE


def _vector3(name: str, value, *, nonzero: bool = False, source: str = "") -> np.ndarray:
    where = f"{source}: " if source else ""
    if isinstance(value, (bool, np.bool_)) or (isinstance(value, (list, tuple))
                                               and any(isinstance(x, (bool, np.bool_)) for x in value)):
        raise ParameterError(f"{where}parameter '{name}': expected 3 numbers (x, y, z), got booleans {value!r}")
    try:
        v = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where}parameter '{name}': expected 3 numbers (x, y, z), got {value!r}") from None
    if v.shape != (3,):
        raise ParameterError(f"{where}parameter '{name}': expected 3 numbers (x, y, z), got {value!r}")
    if not np.all(np.isfinite(v)):
        raise ParameterError(f"{where}parameter '{name}': expected finite numbers, got {value!r}")
    if nonzero and np.any(np.abs(v) < 1e-9):
        raise ParameterError(f"{where}parameter '{name}': expected non-zero sensitivities, got {value!r}")
    return v


@dataclass(frozen=True)
class ImuCalibration:
    """Per-axis bias and signed sensitivity of accelerometer and gyroscope (body axis order x, y, z).

    Attributes:
        accel_bias: counts.
        accel_sensitivity: mV/g, negative for an axis that reads flipped.
        gyro_bias: counts, body x, y, z.
        gyro_sensitivity: mV/(rad/s), signed.
    """

    accel_bias: np.ndarray = field(default_factory=lambda: np.array([510.0, 500.0, 500.0]))
    accel_sensitivity: np.ndarray = field(default_factory=lambda: np.array([-330.0, -330.0, 330.0]))
    gyro_bias: np.ndarray = field(default_factory=lambda: np.array([373.0, 375.0, 370.0]))
    gyro_sensitivity: np.ndarray = field(default_factory=lambda: np.array([190.0, 190.0, 190.0]))

    def __post_init__(self) -> None:
        for name in PARAMETER_NAMES:
            v = _vector3(name, getattr(self, name), nonzero=name.endswith("sensitivity"))
            v.setflags(write=False)
            object.__setattr__(self, name, v)

    # -- raw counts -> SI ---------------------------------------------------------------------
    def accel(self, counts: np.ndarray) -> np.ndarray:
        """Specific force in the body frame, m/s^2, (T, 3), from raw log rows (T, 6)."""
        raw = np.asarray(counts, dtype=float)[..., ACCEL_COLUMNS]
        return (raw - self.accel_bias) * (_COUNTS_TO_MV * G_PER_UNIT / self.accel_sensitivity)

    def gyro(self, counts: np.ndarray) -> np.ndarray:
        """Angular velocity in the body frame, rad/s, (T, 3) ordered x, y, z, from raw rows (T, 6)."""
        raw = np.asarray(counts, dtype=float)[..., GYRO_COLUMNS]
        return (raw - self.gyro_bias) * (_COUNTS_TO_MV / self.gyro_sensitivity)

    def accel_counts(self, specific_force: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`accel`: ideal (unquantised) counts for x, y, z of specific force in m/s^2."""
        return np.asarray(specific_force) * self.accel_sensitivity / (_COUNTS_TO_MV * G_PER_UNIT) + self.accel_bias

    def gyro_counts(self, omega: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`gyro`: ideal counts for body x, y, z angular velocity in rad/s."""
        return np.asarray(omega) * self.gyro_sensitivity / _COUNTS_TO_MV + self.gyro_bias

    # -- ROS parameter form --------------------------------------------------------------------
    def as_parameters(self) -> dict[str, list[float]]:
        """The four ROS parameters of node ``imu_replay_node`` as plain float lists."""
        return {name: [float(x) for x in getattr(self, name)] for name in PARAMETER_NAMES}

    @classmethod
    def from_parameters(cls, params: dict, source: str = "") -> ImuCalibration:
        """From a mapping holding the four parameter names; raises :class:`ParameterError`."""
        missing = [n for n in PARAMETER_NAMES if n not in params]
        if missing:
            where = f"{source}: " if source else ""
            raise ParameterError(f"{where}missing calibration parameter(s) {missing}; expected all of "
                                   f"{list(PARAMETER_NAMES)}")
        return cls(**{n: _vector3(n, params[n], nonzero=n.endswith("sensitivity"), source=source)
                      for n in PARAMETER_NAMES})

    def to_yaml(self, path: str | Path, comment: str = "") -> None:
        """Write a ROS 2 parameters file (``imu_replay_node: ros__parameters: ...``), under a
        temporary name renamed into place (an existing file is replaced whole or not at all)."""
        text = yaml.safe_dump({CALIBRATION_NODE: {"ros__parameters": self.as_parameters()}},
                              default_flow_style=None, sort_keys=False)
        header = "".join(f"# {line}\n" if line else "#\n" for line in comment.splitlines())
        replace_text(path, header + text)

    @classmethod
    def from_yaml(cls, path: str | Path) -> ImuCalibration:
        """Read the calibration from a ROS 2 parameters file; raises :class:`ParameterError`."""
        return cls.from_parameters(read_node_parameters(path, CALIBRATION_NODE), source=str(path))


@dataclass(frozen=True)
class ImuSamples:
    """Calibrated IMU samples, SI units, body frame (REP 103/145).

    Attributes:
        t: (T,) sample times, s, rounded through ROS stamps (ns) exactly as a node reads them from
            the replayed messages, so batch and node compute the same dt to the last bit.
        gyro: (T, 3) angular velocity, rad/s, body x, y, z.
        accel: (T, 3) specific force, m/s^2 (+9.81 on z when level).
    """

    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray


def calibrated_samples(t: np.ndarray, counts: np.ndarray, calibration: ImuCalibration) -> ImuSamples:
    """The one raw-log-to-SI conversion: times ``t`` (T,) s and raw counts (T, 6) through
    ``calibration`` (for every user: batch, tuner, benchmarks, tests)."""
    return ImuSamples(t=quantize_to_stamps(t), gyro=calibration.gyro(counts), accel=calibration.accel(counts))


def default_calibration_file() -> Path:
    """``config/calibration.yaml``: the course rig's calibration (parameters of ``imu_replay_node``)."""
    return config_dir() / "calibration.yaml"


def load_calibration(path: str | Path | None = None) -> ImuCalibration:
    """Calibration from a parameters file (default: the shipped one); raises ParameterError."""
    return ImuCalibration.from_yaml(path or default_calibration_file())
