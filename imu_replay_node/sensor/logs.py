"""Typed, validated loading of the rig's ``imuRaw*.mat`` and ``viconRot*.mat`` logs.

Layout (see ``shared/data/README.md``)::

    imuRaw{N}.mat    vals: uint16 (6, T) raw ADC counts, rows [Ax, Ay, Az, Wz, Wx, Wy]
                     ts:   float64 (1, T) unix seconds, strictly increasing
    viconRot{N}.mat  rots: float64 (3, 3, N) body-to-world rotation matrices (world z up)
                     ts:   float64 (1, N) unix seconds, strictly increasing

Every problem is reported as one :class:`LogFormatError` whose message names the file, the field
and what was expected. Vicon frames whose rotation is NaN (dropouts) are kept and flagged in
:attr:`ViconLog.valid`, never raised on.
"""
from __future__ import annotations

import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy import io

from imu_replay_node.common.errors import LogFormatError
from imu_replay_node.sensor.magnetometer import TESLA_PER_MICROTESLA
from imu_replay_node.sensor.stamps import STAMP_MAX_SECONDS, STAMP_MIN_SECONDS

#: Row order of ``vals`` in the raw IMU log.
IMU_ROWS = ("Ax", "Ay", "Az", "Wz", "Wx", "Wy")


@dataclass(frozen=True)
class ImuLog:
    """Raw IMU log.

    Attributes:
        path: file the log was read from.
        counts: (T, 6) raw ADC counts, columns [Ax, Ay, Az, Wz, Wx, Wy]: float64, or the file's
            own dtype (uint16: 12 B/sample instead of 48) when loaded with ``float_counts=False``.
        t: (T,) float64 sample times, unix seconds, strictly increasing.
    """

    path: Path
    counts: np.ndarray
    t: np.ndarray

    def __len__(self) -> int:
        return self.t.shape[0]


@dataclass(frozen=True)
class ViconLog:
    """Vicon ground truth.

    Attributes:
        path: file the log was read from.
        rotations: (N, 3, 3) body-to-world rotation matrices (ENU-like world, z up); NaN frames kept.
        t: (N,) float64 frame times, unix seconds, strictly increasing.
        valid: (N,) bool, False where the frame is a dropout (non-finite rotation).
    """

    path: Path
    rotations: np.ndarray
    t: np.ndarray
    valid: np.ndarray

    def __len__(self) -> int:
        return self.t.shape[0]


def _load_mat(path: Path) -> dict:
    if not path.is_file():
        raise LogFormatError(path, None, "file not found")
    try:
        return io.loadmat(str(path))
    except (ValueError, OSError, TypeError, IndexError, KeyError, EOFError,
            NotImplementedError, zipfile.BadZipFile) as exc:
        raise LogFormatError(path, None, f"not a readable MATLAB .mat file ({exc})") from None
    except Exception as exc:  # scipy raises assorted types on corrupt files
        raise LogFormatError(path, None, f"not a readable MATLAB .mat file ({type(exc).__name__}: {exc})") from None


def _field(path: Path, data: dict, name: str) -> np.ndarray:
    if name not in data:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise LogFormatError(path, name, f"missing (file has keys {keys})")
    value = data[name]
    if not isinstance(value, np.ndarray) or value.dtype == object:
        raise LogFormatError(path, name, f"expected a numeric array, got {type(value).__name__}")
    return value


def _timestamps(path: Path, raw: np.ndarray, name: str = "ts") -> np.ndarray:
    if raw.ndim != 2 or raw.shape[0] != 1:
        raise LogFormatError(path, name, f"expected shape (1, N), got {raw.shape}")
    if not np.issubdtype(raw.dtype, np.floating):
        raise LogFormatError(path, name, f"expected float64 unix seconds, got dtype {raw.dtype}")
    t = raw[0].astype(np.float64)
    if t.size == 0:
        raise LogFormatError(path, name, "expected at least one sample, got an empty array")
    bad = np.flatnonzero(~np.isfinite(t))
    if bad.size:
        raise LogFormatError(path, name, f"expected finite times, got {t[bad[0]]} at index {bad[0]}")
    # ROS stamps are int32 sec + uint32 nanosec: beyond that a stamp would wrap (2100 -> 1963)
    out = np.flatnonzero((t < STAMP_MIN_SECONDS) | (t >= STAMP_MAX_SECONDS))
    if out.size:
        raise LogFormatError(path, name, f"expected unix seconds a ROS stamp can hold (int32 sec: 0 to "
                                         f"{STAMP_MAX_SECONDS - 1:.0f}, i.e. before 2038-01-19T03:14:08Z), "
                                         f"got {float(t[out[0]])!r} at index {out[0]}")
    back = np.flatnonzero(np.diff(t) <= 0.0)
    if back.size:
        i = back[0]
        raise LogFormatError(path, name, f"expected strictly increasing times, got {float(t[i])!r} then "
                                         f"{float(t[i + 1])!r} at index {i + 1}")
    return t


def load_imu_log(path: str | Path, float_counts: bool = True) -> ImuLog:
    """Read and validate an ``imuRaw*.mat`` file; raises :class:`LogFormatError`. ``float_counts``:
    counts as float64 (T, 6); else in the file's dtype (a view of ``vals``, for long logs converted
    chunk by chunk)."""
    path = Path(path)
    data = _load_mat(path)
    vals = _field(path, data, "vals")
    if vals.ndim != 2 or vals.shape[0] != 6:
        raise LogFormatError(path, "vals", f"expected shape (6, T) rows {list(IMU_ROWS)}, got {vals.shape}")
    if not (np.issubdtype(vals.dtype, np.integer) or np.issubdtype(vals.dtype, np.floating)):
        raise LogFormatError(path, "vals", f"expected integer ADC counts (uint16), got dtype {vals.dtype}")
    t = _timestamps(path, _field(path, data, "ts"))
    if vals.shape[1] != t.size:
        raise LogFormatError(path, "vals", f"expected {t.size} columns to match 'ts', got {vals.shape[1]}")
    counts = vals.T.astype(np.float64) if float_counts else vals.T
    if not np.issubdtype(counts.dtype, np.integer) and not np.all(np.isfinite(counts)):
        raise LogFormatError(path, "vals", "expected finite counts, got NaN or Inf")
    if counts.min() < 0 or counts.max() > 65535:
        raise LogFormatError(path, "vals", f"expected counts in [0, 65535], got [{counts.min()}, {counts.max()}]")
    counts.setflags(write=False)
    t.setflags(write=False)
    return ImuLog(path=path, counts=counts, t=t)


def load_vicon_log(path: str | Path) -> ViconLog:
    """Read and validate a ``viconRot*.mat`` file; NaN frames are flagged, not rejected."""
    path = Path(path)
    data = _load_mat(path)
    rots = _field(path, data, "rots")
    if rots.ndim != 3 or rots.shape[:2] != (3, 3):
        raise LogFormatError(path, "rots", f"expected shape (3, 3, N), got {rots.shape}")
    if not np.issubdtype(rots.dtype, np.floating):
        raise LogFormatError(path, "rots", f"expected float64 rotation matrices, got dtype {rots.dtype}")
    t = _timestamps(path, _field(path, data, "ts"))
    if rots.shape[2] != t.size:
        raise LogFormatError(path, "rots", f"expected {t.size} frames to match 'ts', got {rots.shape[2]}")
    rotations = np.ascontiguousarray(np.moveaxis(rots, 2, 0), dtype=np.float64)
    valid = np.all(np.isfinite(rotations), axis=(1, 2))
    # A finite frame must be a rotation; anything else is a corrupt file, not a dropout.
    if valid.any():
        r = rotations[valid]
        ortho = np.abs(np.einsum("nji,njk->nik", r, r) - np.eye(3)).max(axis=(1, 2))
        det = np.linalg.det(r)
        bad = np.flatnonzero((ortho > 1e-3) | (np.abs(det - 1.0) > 1e-3))
        if bad.size:
            k = np.flatnonzero(valid)[bad[0]]
            raise LogFormatError(path, "rots", f"expected rotation matrices (R^T R = I, det 1), frame {k} is not")
    if not valid.any():
        raise LogFormatError(path, "rots", "expected at least one finite rotation, all frames are NaN")
    for a in (rotations, t, valid):
        a.setflags(write=False)
    return ViconLog(path=path, rotations=rotations, t=t, valid=valid)


def imu_path(data_dir: str | Path, dataset: int | str) -> Path:
    """``<data_dir>/imu/imuRaw<dataset>.mat``."""
    return Path(data_dir) / "imu" / f"imuRaw{dataset}.mat"


def vicon_path(data_dir: str | Path, dataset: int | str) -> Path:
    """``<data_dir>/vicon/viconRot<dataset>.mat``."""
    return Path(data_dir) / "vicon" / f"viconRot{dataset}.mat"


def available_datasets(data_dir: str | Path) -> list[str]:
    """The dataset names of ``data_dir`` (``imu/imuRaw<name>.mat``), numbers first in their order."""
    names = [p.name[len("imuRaw"):-len(".mat")] for p in (Path(data_dir) / "imu").glob("imuRaw*.mat")]
    return sorted(names, key=lambda n: (not n.isdigit(), int(n) if n.isdigit() else 0, n))


def load_dataset(data_dir: str | Path, dataset: int | str, float_counts: bool = True) -> tuple[ImuLog, ViconLog | None]:
    """IMU log of a dataset (``float_counts``: as :func:`load_imu_log`) and its Vicon log, or
    ``None`` where no Vicon file exists. A dataset without its IMU file is an error naming the
    datasets that ``data_dir`` holds."""
    path = imu_path(data_dir, dataset)
    if not path.is_file():
        there = available_datasets(data_dir)
        raise LogFormatError(path, None, f"file not found: no dataset '{dataset}' in {data_dir} ("
                                         + (f"datasets there: {', '.join(there)})" if there else
                                            "it holds no imu/imuRaw<N>.mat: is it the data folder?)"))
    imu = load_imu_log(path, float_counts=float_counts)
    vp = vicon_path(data_dir, dataset)
    return imu, (load_vicon_log(vp) if vp.exists() else None)


@dataclass(frozen=True)
class SiLog:
    """An IMU log already in SI units (a foreign sensor: BROAD-layout ``.mat`` or a rosbag2 bag).

    Attributes:
        path: file or bag the log was read from.
        t: (T,) sample times (stamps), s: increasing for a BROAD-layout file, as they came for a bag.
        gyro: (T, 3) angular velocity, rad/s, body x, y, z.
        accel: (T, 3) specific force, m/s^2, body x, y, z (+9.81 on z when level).
        truth: (T, 4) body-to-world truth quaternions (w, x, y, z), world ENU, NaN where lost, or None.
        movement: (T,) bool, the samples a benchmark scores (BROAD's ``movement``), or None.
        mag: (T, 3) magnetic field, **tesla** (SI, as in sensor_msgs/MagneticField), body frame, or
            None when the log has no magnetometer (the course rig's logs, bags without one).
        received: (T,) receive times, s (a bag's log times), or None where unknown.
    """

    path: Path
    t: np.ndarray
    gyro: np.ndarray
    accel: np.ndarray
    truth: np.ndarray | None = None
    movement: np.ndarray | None = None
    mag: np.ndarray | None = None
    received: np.ndarray | None = None

    def __len__(self) -> int:
        return self.t.shape[0]


#: Fields of a BROAD-layout file (Laidig et al., BROAD benchmark): required, then optional.
BROAD_FIELDS = ("imu_gyr", "imu_acc", "sampling_rate")
BROAD_OPTIONAL = ("imu_mag", "opt_quat", "movement")
#: Plausible range of the median |imu_mag| of a BROAD-layout file, uT: Earth's field is 25-65 uT and a
#: MEMS magnetometer's range a few mT; a median outside means another unit (tesla, gauss, nT).
BROAD_MAG_MEDIAN_RANGE_UT = (1.0, 5000.0)


def is_broad_layout(data: dict) -> bool:
    """True when a loaded ``.mat`` has the BROAD fields."""
    return all(name in data for name in BROAD_FIELDS)


#: Units of the BROAD layout's measurement fields (SI, as floating-point numbers).
BROAD_UNITS = {"imu_gyr": "rad/s", "imu_acc": "m/s^2", "imu_mag": "uT", "opt_quat": "unit quaternions (w, x, y, z)"}


def _floats(path: Path, data: dict, name: str) -> np.ndarray:
    """Field ``name`` as float64, refusing what is not real floating point: text, complex, boolean or
    integer arrays (integers would be raw counts, e.g. int16 mrad/s, not the layout's SI units)."""
    value = _field(path, data, name)
    if not np.issubdtype(value.dtype, np.floating):
        raise LogFormatError(path, name, f"expected floating-point {BROAD_UNITS[name]}, got dtype {value.dtype}"
                             + (" (raw counts? convert to SI units first)" if np.issubdtype(value.dtype, np.integer)
                                else ""))
    return value.astype(np.float64)


def _columns3(path: Path, data: dict, name: str, n: int | None) -> np.ndarray:
    value = _floats(path, data, name)
    if value.ndim != 2 or value.shape[1] != 3 or (n is not None and value.shape[0] != n):
        expected = f"({n if n is not None else 'T'}, 3)"
        raise LogFormatError(path, name, f"expected shape {expected}, got {value.shape}")
    return np.ascontiguousarray(value)


def _truth(path: Path, data: dict, n: int) -> np.ndarray:
    """``opt_quat`` (T, 4) w-first, normalised; rows that are no rotation (non-finite, or a norm
    outside 0.9-1.1, e.g. the zeros some exporters write for lost frames) become NaN: missing truth,
    as BROAD marks it."""
    truth = _floats(path, data, "opt_quat")
    if truth.shape != (n, 4):
        raise LogFormatError(path, "opt_quat", f"expected shape ({n}, 4) quaternions (w, x, y, z), got {truth.shape}")
    with np.errstate(invalid="ignore", over="ignore"):
        norm = np.sqrt(np.sum(truth * truth, axis=1))
        ok = np.isfinite(norm) & (np.abs(norm - 1.0) <= 0.1)
    out = np.full_like(truth, np.nan)
    out[ok] = truth[ok] / norm[ok, None]
    return out


def _movement(path: Path, data: dict, n: int) -> np.ndarray:
    """``movement`` (T,) flags: finite numbers or booleans, non-zero = moving."""
    value = _field(path, data, "movement")
    if not (np.issubdtype(value.dtype, np.number) or value.dtype == bool) or np.iscomplexobj(value):
        raise LogFormatError(path, "movement", f"expected 0/1 flags, got dtype {value.dtype}")
    flags = value.ravel()
    if flags.shape != (n,):
        raise LogFormatError(path, "movement", f"expected {n} flags, got {value.shape}")
    bad = np.flatnonzero(~np.isfinite(flags.astype(np.float64)))
    if bad.size:
        raise LogFormatError(path, "movement", f"expected 0/1 flags, got {flags[bad[0]]} at row {bad[0]}")
    return flags != 0


def _magnetometer(path: Path, data: dict, n: int) -> np.ndarray:
    """``imu_mag`` (T, 3) uT of a BROAD-layout file, validated, in tesla."""
    mag_ut = _columns3(path, data, "imu_mag", n)
    bad = np.flatnonzero(~np.all(np.isfinite(mag_ut), axis=1))
    if bad.size:
        raise LogFormatError(path, "imu_mag", f"expected finite values (uT), got {mag_ut[bad[0]].tolist()} at row "
                                              f"{bad[0]}")
    median = float(np.median(np.linalg.norm(mag_ut, axis=1)))
    low, high = BROAD_MAG_MEDIAN_RANGE_UT
    if not low <= median <= high:
        raise LogFormatError(path, "imu_mag", f"expected microtesla (median |m| {low:g}-{high:g} uT; Earth's field "
                                              f"is 25-65 uT), got a median |m| of {median:.6g}: another unit?")
    mag = mag_ut * TESLA_PER_MICROTESLA                       # uT -> T (SI, sensor_msgs/MagneticField)
    mag.setflags(write=False)
    return mag


def is_bag_path(path: str | Path) -> bool:
    """Whether the tools read ``path`` as a rosbag2 bag (a folder, ``.mcap`` or ``.db3``), not a ``.mat`` log."""
    path = Path(path)
    return path.is_dir() or path.suffix in (".mcap", ".db3")


def require_broad_layout(path: str | Path, data: dict, expected: str, rig_hint: str) -> None:
    """Raise :class:`LogFormatError` naming the keys found unless ``data`` (a loaded ``.mat``) has
    the BROAD layout: "unknown layout: expected ``expected``", and ``rig_hint`` when the file
    looks like the course rig's raw-count log (``vals`` and ``ts``)."""
    if is_broad_layout(data):
        return
    keys = sorted(k for k in data if not k.startswith("__"))
    hint = rig_hint if "vals" in keys and "ts" in keys else ""
    raise LogFormatError(path, None, f"unknown layout: expected {expected}, found keys {keys}{hint}")


def load_broad_log(path: str | Path, data: dict | None = None) -> SiLog:
    """Read and validate a BROAD-layout ``.mat`` (``imu_gyr`` rad/s, ``imu_acc`` m/s^2 (T, 3),
    ``sampling_rate`` Hz; optional ``imu_mag`` uT, ``opt_quat`` (T, 4) w-first, ``movement`` (T, 1));
    sample k is at ``k / sampling_rate``. Raises :class:`LogFormatError`.

    ``imu_mag`` becomes :attr:`SiLog.mag` in tesla. BROAD marks missing data only in its optical
    truth (``opt_quat`` NaN where the cameras lost the body, kept here; other rows that are no
    rotation become NaN too); its IMU channels are always finite, so a non-finite gyro,
    accelerometer or magnetometer sample is a corrupt file and an error, as are measurement fields
    that are not floating point and a median ``|imu_mag|`` outside
    :data:`BROAD_MAG_MEDIAN_RANGE_UT` (a file in another unit)."""
    path = Path(path)
    data = _load_mat(path) if data is None else data
    missing = [name for name in BROAD_FIELDS if name not in data]
    if missing:
        keys = sorted(k for k in data if not k.startswith("__"))
        raise LogFormatError(path, missing[0], f"missing: expected a BROAD-layout file with {list(BROAD_FIELDS)} "
                                               f"(file has keys {keys})")
    gyro = _columns3(path, data, "imu_gyr", None)
    n = gyro.shape[0]
    accel = _columns3(path, data, "imu_acc", n)
    rate = _field(path, data, "sampling_rate")
    if not np.issubdtype(rate.dtype, np.number) or np.iscomplexobj(rate):
        raise LogFormatError(path, "sampling_rate", f"expected one rate in Hz, got dtype {rate.dtype}")
    rate = rate.astype(np.float64).ravel()
    if rate.size != 1 or not np.isfinite(rate[0]) or not 0.1 <= rate[0] <= 1e5:
        raise LogFormatError(path, "sampling_rate", f"expected one rate in [0.1, 1e5] Hz, got {rate.tolist()}")
    if n < 2:
        raise LogFormatError(path, "imu_gyr", f"expected at least 2 samples, got {n}")
    for name, arr in (("imu_gyr", gyro), ("imu_acc", accel)):
        bad = np.flatnonzero(~np.all(np.isfinite(arr), axis=1))
        if bad.size:
            raise LogFormatError(path, name, f"expected finite values, got {arr[bad[0]].tolist()} at row {bad[0]}")
    mag = _magnetometer(path, data, n) if "imu_mag" in data else None
    truth = _truth(path, data, n) if "opt_quat" in data else None
    movement = _movement(path, data, n) if "movement" in data else None
    t = np.arange(n, dtype=np.float64) / rate[0]
    return SiLog(path=path, t=t, gyro=gyro, accel=accel, truth=truth, movement=movement, mag=mag)


def load_mat(path: str | Path) -> dict:
    """The variables of a ``.mat`` file; raises :class:`LogFormatError` when it is not one."""
    return _load_mat(Path(path))
