"""Bags that prove their integrity (issue 27, items 2, 8, 10-12): the project writes mcap chunks with
their CRC32, every reader checks it and names a damaged chunk in one line, ``ukf_bag reindex``
leaves damaged chunks out, verifies what it rebuilt and, with ``--force``, repairs a bag that
still has its metadata.yaml; topic names resolve as ROS resolves them; invalid stamps and a
magnetometer in another frame are dropped by the node and refused or dropped alike offline."""
from __future__ import annotations

import zlib
from pathlib import Path

import numpy as np
import pytest
from helpers import IMU_TYPE, MAG_TYPE, assert_one_line_error, imu_cdr, mag_cdr, simulated_motion, write_bag

from ukf_orientation_node.io import bag_reader
from ukf_orientation_node.io.bags import bag_writer, reindex_bag
from ukf_orientation_node.offline import bag_tool, batch

IMU, MAG = "/imu/data_raw", "/imu/mag"


def _chunks(mcap: Path) -> list[tuple[int, int]]:
    """(stored CRC, CRC of the records) of every chunk of an mcap file."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    with mcap.open("rb") as f:
        return [(r.uncompressed_crc, zlib.crc32(r.data)) for r in StreamReader(f, emit_chunks=True).records
                if isinstance(r, Chunk)]


def _project_bag(path: Path, n: int = 600, per_chunk: int = 200) -> Path:
    """An IMU bag written by :func:`bag_writer` (what the recorder and ``ukf_batch --bag`` use), a
    chunk every ``per_chunk`` messages."""
    t, gyro, accel, _, _ = simulated_motion(seconds=n / 50.0 + 5.0)
    with bag_writer(path) as w:
        conn = w.add_connection(IMU, IMU_TYPE, typestore=bag_reader.typestore())
        for k in range(n):
            w.write(conn, int(round(t[k] * 1e9)), imu_cdr(t[k], gyro[k], accel[k]))
            if k % per_chunk == per_chunk - 1:
                w.storage.close_chunk()
    return path


def _flip(mcap: Path, chunk: int) -> None:
    """Flip one bit in the records of the ``chunk``-th chunk (0-based)."""
    from mcap.records import Chunk
    from mcap.stream_reader import StreamReader
    data = bytearray(mcap.read_bytes())
    with mcap.open("rb") as f:
        chunks = [r for r in StreamReader(f, emit_chunks=True).records if isinstance(r, Chunk)]
    at = data.find(bytes(chunks[chunk].data[100:140]))
    assert at > 0
    data[at + 20] ^= 0x08
    mcap.write_bytes(bytes(data))


def test_every_chunk_the_project_writes_carries_its_crc(tmp_path):
    bag = _project_bag(tmp_path / "bag")
    crcs = _chunks(next(bag.glob("*.mcap")))
    assert len(crcs) == 3 and all(stored == computed != 0 for stored, computed in crcs), crcs


def test_a_flipped_bit_is_one_line_in_every_reader_and_reindex_leaves_its_chunk_out(tmp_path, capsys):
    bag = _project_bag(tmp_path / "bag")
    mcap = next(bag.glob("*.mcap"))
    _flip(mcap, 1)
    with pytest.raises(SystemExit):
        batch.main(["--input", str(bag), "--out", str(tmp_path / "out")])
    assert_one_line_error(capsys.readouterr().err, "damaged mcap chunk at byte", "CRC mismatch",
                          f"ukf_bag reindex --force {bag}")
    damaged = r"damaged record after \d+ messages of /imu/data_raw \(Chunk checksum mismatch"
    with pytest.raises(bag_reader.LogFormatError, match=damaged):
        with bag_reader.open_reader(bag) as r:       # rosbags' reader, through the project's wrapper
            list(bag_reader.checked_messages(r, list(r.connections), bag))
    with pytest.raises(bag_reader.LogFormatError, match="already has a metadata.yaml.*--force"):
        reindex_bag(bag)
    done = reindex_bag(bag, force=True)
    assert done.counts == {IMU: 400} and done.damaged_chunks == 1 and done.complete
    assert (bag / "metadata.yaml.orig").is_file() and done.kept_as == mcap.with_name(mcap.name + ".orig")
    t, _, gyro, _ = bag_reader.read_imu_arrays(bag, IMU)          # the two good chunks, CRCs checked
    assert t.size == 400 and np.all(np.isfinite(gyro))
    assert all(stored == computed for stored, computed in _chunks(next(bag.glob("*.mcap"))))
    with pytest.raises(bag_reader.LogFormatError, match="from an earlier reindex"):
        reindex_bag(bag, force=True)                   # the .orig files are not overwritten


def test_a_cut_off_bag_that_kept_its_metadata_is_repaired_as_advised(tmp_path, capsys):
    bag = _project_bag(tmp_path / "bag")
    mcap = next(bag.glob("*.mcap"))
    data = mcap.read_bytes()
    mcap.write_bytes(data[: len(data) * 3 // 4])
    with pytest.raises(SystemExit):
        bag_tool.main(["info", str(bag)])
    line = assert_one_line_error(capsys.readouterr().err, "ukf_bag reindex --force")
    advice = line.split("try: ")[1].split()
    assert bag_tool.main(advice[1:]) == 0                           # the advice works as given
    out = capsys.readouterr().out
    assert "400 messages" in out and "cut off" in out and "read back and verified" in out, out


def test_sqlite_reindex_names_the_kept_file_and_moves_its_journal(tmp_path, capsys):
    t, gyro, accel, _, _ = simulated_motion(seconds=8.0)
    bag = write_bag(tmp_path / "bag", [(IMU, IMU_TYPE, int(t[k] * 1e9), imu_cdr(t[k], gyro[k], accel[k]))
                                       for k in range(100)], storage="sqlite3")
    (bag / "metadata.yaml").unlink()
    (db,) = bag.glob("*.db3")
    db.with_name(db.name + "-journal").write_bytes(b"")             # what a kill can leave beside it
    assert bag_tool.main(["reindex", str(bag)]) == 0
    out = capsys.readouterr().out
    assert f"kept as {db.name}.orig" in out and ".mcap" not in out, out
    assert not db.with_name(db.name + "-journal").exists() and db.with_name(db.name + ".orig-journal").exists()
    assert bag_reader.read_imu_arrays(bag, IMU)[0].size == 100


@pytest.mark.parametrize("name", ["imu/data_raw", "/imu/data_raw/", " /imu/data_raw"])
def test_topic_names_resolve_as_ros_resolves_them(tmp_path, name):
    bag = _project_bag(tmp_path / "bag", n=200)
    t, _, _, _ = bag_reader.read_imu_arrays(bag, name)
    assert t.size == 200
    with pytest.raises(bag_reader.LogFormatError, match=r"expected topic /imu/data in the bag, found \['/imu/data_r"):
        bag_reader.read_imu_arrays(bag, "imu/data")


def test_an_invalid_stamp_is_dropped_by_the_batch_as_by_the_node(tmp_path, ros_context):
    """``nanosec >= 1e9`` or a negative ``sec`` is no ROS time: the sample is dropped (counted as
    non-finite) by both."""
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu

    from ukf_orientation_node.ros.filter_node import UkfOrientationNode
    t, gyro, accel, _, _ = simulated_motion(seconds=8.0)
    invalid = {50: (int(t[50]), 1_500_000_000), 90: (-5, 0)}
    raws = [imu_cdr(t[k], gyro[k], accel[k], stamp=invalid.get(k)) for k in range(200)]
    bag = write_bag(tmp_path / "bag", [(IMU, IMU_TYPE, int(t[k] * 1e9), raws[k]) for k in range(200)])
    stamps, received, g, a = bag_reader.read_imu_arrays(bag, IMU)
    assert np.isnan(stamps[[50, 90]]).all() and np.isfinite(np.delete(stamps, [50, 90])).all()
    from ukf_orientation_node.core.profiles import load_filter_config
    from ukf_orientation_node.core.ukf import run_filter
    offline = run_filter(stamps, g, a, load_filter_config(), received=received)
    node = UkfOrientationNode(context=ros_context)
    q = []
    for k in range(200):
        node._on_imu(deserialize_message(raws[k], Imu), received[k])
        q.append(node.ukf.q)
    assert offline.status.dropped_nonfinite == node.ukf.status.dropped_nonfinite == 2
    np.testing.assert_array_equal(np.array(q)[offline.used], offline.q[offline.used])
    node.destroy_node()


def test_a_magnetometer_in_another_frame_is_refused_offline_and_dropped_by_the_node(tmp_path, ros_context, capsys):
    from rclpy.parameter import Parameter
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import Imu, MagneticField

    from ukf_orientation_node.ros.filter_node import UkfOrientationNode
    t, gyro, accel, mag, _ = simulated_motion(seconds=8.0)
    messages = []
    for k in range(200):
        messages.append((IMU, IMU_TYPE, int(t[k] * 1e9), imu_cdr(t[k], gyro[k], accel[k], "imu_link")))
        messages.append((MAG, MAG_TYPE, int(t[k] * 1e9) + 1, mag_cdr(t[k], mag[k], "mag_link")))
    bag = write_bag(tmp_path / "bag", messages)
    with pytest.raises(SystemExit):
        batch.main(["--input", str(bag), "--mag", "--out", str(tmp_path / "out")])
    assert_one_line_error(capsys.readouterr().err, "frame_id 'mag_link' is not the IMU's 'imu_link'")
    node = UkfOrientationNode(context=ros_context, parameter_overrides=[Parameter("use_mag", value=True)])
    for topic, _, _, raw in messages:
        if topic == MAG:
            node._on_mag(deserialize_message(raw, MagneticField))
        else:
            node._on_imu(deserialize_message(raw, Imu))
    assert node.counters["mag_dropped_frame"] == 199 and node.ukf.status.mag_samples == 0
    warnings = [ln for ln in capsys.readouterr().err.splitlines() if "is not the IMU's" in ln]
    assert len(warnings) <= 1
    node.destroy_node()
