"""Bags: ``ukf_batch --input BAG`` reads the bag chunk by chunk (``bag_reader``: the raw CDR bytes
parsed with numpy), in order of arrival with the log times, and streams it through the filter;
what it reads equals rosbags' deserialiser per message, and its CSV the in-memory run over those
samples, exactly. Speed and memory: ``benchmarks/long_logs.py --input bag``."""
from __future__ import annotations

from functools import partial
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_one_line_error, si_signals
from helpers import bag_typestore, imu_cdr, IMU_TYPE, mag_cdr, MAG_TYPE, write_bag

from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.logs import SiLog
from imu_replay_node.sensor.stamps import seconds_from_stamp
from ukf_orientation_node.core.profiles import load_filter_config
from ukf_orientation_node.core.ukf import run_filter
from ukf_orientation_node.io import bag_reader, cdr, streaming
from ukf_orientation_node.offline.batch import CSV_COLUMNS, BatchResult, write_csv
from ukf_orientation_node.offline.batch import main as batch_main

IMU, MAG = "/imu/data_raw", "/imu/mag"




# -- bags ------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def motion():
    """About 2,500 samples (25 s at ~100 Hz) of simulated hand motion in SI units, times from 1000 s."""
    t, gyro, accel = si_signals(sim.simulate(seed=4, duration=25.0, frozen_gyro_episodes=0))
    return 1000.0 + (t - t[0]), gyro, accel








def _plain_messages(motion) -> list[tuple[str, str, int, bytes]]:
    t, gyro, accel = motion
    return [(IMU, IMU_TYPE, int(round(t[k] * 1e9)), imu_cdr(t[k], gyro[k], accel[k])) for k in range(t.size)]


def _messy_messages(motion) -> list[tuple[str, str, int, bytes]]:
    """What real recordings hold: a magnetometer topic interleaved, two frame_id lengths (two
    message sizes), a NaN sample, a repeated stamp with other values, neighbours swapped (header
    stamps out of order, receive times in order), a big-endian message."""
    t, gyro, accel = motion
    stamps = t.copy()
    for k in (40, 700, 1900):
        stamps[k], stamps[k + 1] = stamps[k + 1], stamps[k]
    out = []
    for k in range(t.size):
        log_ns = int(round(t[k] * 1e9))
        g = gyro[k] if k != 333 else np.array([np.nan, 0.0, 0.0])
        big = k == 1234
        out.append((IMU, IMU_TYPE, log_ns, imu_cdr(stamps[k], g, accel[k], "imu" if k % 7 == 0 else "imu_link",
                                                    little_endian=not big)))
        if k == 500:                                     # same stamp as sample 500, other values
            out.append((IMU, IMU_TYPE, log_ns + 1, imu_cdr(stamps[k], gyro[k] + 1.0, accel[k])))
        if k % 3 == 0:
            out.append((MAG, MAG_TYPE, log_ns + 2, mag_cdr(t[k] + 0.001, 1e-6 * np.array([20.0, k % 11, -40.0]))))
    return out


@pytest.fixture(scope="module", params=["mcap", "sqlite3"])
def storage(request):
    return request.param


@pytest.fixture(scope="module", params=["plain", "messy"])
def bag(request, motion, storage, tmp_path_factory):
    messages = (_plain_messages if request.param == "plain" else _messy_messages)(motion)
    return write_bag(tmp_path_factory.mktemp("bags") / f"{request.param}_{storage}", messages, storage)


# -- the reference: rosbags' deserialiser, every message in the order it gives them ------------------------
def _reference_arrays(path: Path, topic: str = IMU):
    """Stamps, log times (s), gyro and accel of every ``topic`` message as rosbags deserialises
    them, in its (log-time) order."""
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)], default_typestore=bag_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        rows = []
        for conn, log_time, raw in r.messages(connections=conns):
            m = r.deserialize(raw, conn.msgtype)
            w, a = m.angular_velocity, m.linear_acceleration
            rows.append((seconds_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec), log_time * 1e-9,
                         w.x, w.y, w.z, a.x, a.y, a.z))
    data = np.asarray(rows, dtype=float).reshape(-1, 8)
    return data[:, 0].copy(), data[:, 1].copy(), np.ascontiguousarray(data[:, 2:5]), np.ascontiguousarray(data[:, 5:8])


def _reference_csv(path: Path, bag: Path, smooth: bool) -> bytes:
    """The CSV of one in-memory run_filter over the reference samples (receive times included)."""
    t, received, gyro, accel = _reference_arrays(bag)
    log = SiLog(path=bag, t=t, gyro=gyro, accel=accel, received=received)
    out = run_filter(log.t, log.gyro, log.accel, load_filter_config(), smooth=smooth, received=received)
    write_csv(path, BatchResult(imu=log, accel=log.accel, gyro=log.gyro, output=out))
    return path.read_bytes()


# -- the tests ------------------------------------------------------------------------------------------
def test_read_imu_equals_the_rosbags_deserialiser(bag, motion):
    from ukf_orientation_node.io.bag_reader import read_imu
    want = _reference_arrays(bag)
    assert want[0].size == motion[0].size + bag.name.startswith("messy")     # every message, the repeat too
    log = read_imu(bag, IMU)
    for got, ref in zip((log.t, log.received, log.gyro, log.accel), want):
        np.testing.assert_array_equal(got, ref)
    chunks = list(bag_reader.imu_chunks(bag, IMU, chunk=300))
    assert {c[0].size for c in chunks[:-1]} == {300}
    for got, ref in zip((np.concatenate(c) for c in zip(*chunks)), want):
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("smooth", [False, True])
def test_ukf_batch_input_bag_writes_the_csv_of_the_in_memory_run(bag, smooth, tmp_path, capsys):
    want = _reference_csv(tmp_path / "reference.csv", bag, smooth)
    out = tmp_path / "out"
    assert batch_main(["--input", str(bag), "--out", str(out)] + (["--smooth"] if smooth else [])) == 0
    assert (out / f"{bag.name}.csv").read_bytes() == want
    assert sorted(p.name for p in out.iterdir()) == [f"{bag.name}.csv"]            # no temporaries left
    n = len(want.splitlines()) - 1
    printed = capsys.readouterr().out
    assert f"{bag}: {len(_reference_arrays(bag)[0])} samples, {n} used -> {out / bag.name}.csv" in printed
    if bag.name.startswith("messy"):     # the input rules, said in the line: the NaN, a swapped stamp, the repeat
        assert "1 non-finite" in printed and "out of stamp order" in printed and "stamp not advancing" in printed


@pytest.mark.parametrize("smooth", [False, True])
def test_streamed_in_chunks_shorter_than_the_bag_gives_the_same_csv(bag, smooth, tmp_path):
    want = _reference_csv(tmp_path / "reference.csv", bag, smooth)
    run = streaming.stream_smoother if smooth else streaming.stream_filter
    kw = {"chunk": 211} if smooth else {}
    summary = bag_reader.stream_imu(bag, IMU, partial(run, config=load_filter_config(), csv_path=tmp_path / "s.csv",
                                                      columns=list(CSV_COLUMNS), **kw), chunk=257)
    assert summary.rows == len(want.splitlines()) - 1 > 2000
    assert (tmp_path / "s.csv").read_bytes() == want


def test_messy_bag_outcomes_are_the_input_rules(bag):
    """What the rules make of the messy recording: the NaN sample dropped, of each swapped pair the
    later-arriving older stamp dropped, the repeated stamp placed by its receive time."""
    t, received, gyro, accel = _reference_arrays(bag)
    st = run_filter(t, gyro, accel, load_filter_config(), received=received).status
    messy = bag.name.startswith("messy")
    counts = (st.dropped_nonfinite, st.dropped_out_of_order, st.stamps_not_advancing)
    assert counts == ((1, 3, 1) if messy else (0, 0, 0))
    assert st.dropped_out_of_range == st.dropped_repeated_stamp == st.time_jump_resets == 0


def test_vectorised_cdr_rows_equal_parse_imu(motion):
    t, gyro, accel = motion
    raws = [imu_cdr(t[k], gyro[k], accel[k]) for k in range(50)]
    rows = np.frombuffer(b"".join(raws), np.uint8).reshape(50, -1)
    sec, nanosec, g, a = cdr.parse_imu_rows(rows)
    for k, raw in enumerate(raws):
        s = cdr.parse_imu(raw)
        assert (sec[k], nanosec[k]) == (s.sec, s.nanosec)
        assert tuple(g[k]) == s.gyro and tuple(a[k]) == s.accel
    assert cdr.parse_imu_rows(rows[:, :-8]) is None                        # too short: one by one
    big = np.frombuffer(imu_cdr(t[0], gyro[0], accel[0], little_endian=False), np.uint8)[None, :]
    assert cdr.parse_imu_rows(big) is None and cdr.parse_imu(big.tobytes()).gyro == tuple(gyro[0])


def test_magnetic_field_topic_beside_the_imu(motion, storage, tmp_path):
    """The reader also returns a sensor_msgs/MagneticField topic (t, field in tesla, in stamp
    order), from a bag holding both topics interleaved; the IMU topic reads as before."""
    bag = write_bag(tmp_path / "both", _messy_messages(motion), storage)
    from rosbags.highlevel import AnyReader
    with AnyReader([bag], default_typestore=bag_typestore()) as r:
        ref = [(seconds_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec),
                (m.magnetic_field.x, m.magnetic_field.y, m.magnetic_field.z))
               for m in (r.deserialize(raw, c.msgtype) for c, _, raw in
                         r.messages(connections=[c for c in r.connections if c.topic == MAG]))]
    t_ref, field_ref = np.array([x[0] for x in ref]), np.array([x[1] for x in ref])
    t_mag, field = bag_reader.read_magnetic_field(bag, MAG)
    np.testing.assert_array_equal(t_mag, t_ref)
    np.testing.assert_array_equal(field, field_ref)
    assert 1e-5 < np.abs(field).max() < 1e-4                                  # tesla, as recorded
    for got, want in zip(bag_reader.read_imu_arrays(bag, IMU), _reference_arrays(bag)):
        np.testing.assert_array_equal(got, want)
    with pytest.raises(bag_reader.LogFormatError, match=f"expected {MAG_TYPE}, got {IMU_TYPE}"):
        bag_reader.read_magnetic_field(bag, IMU)


# -- mcap files written by other writers (the mcap library) -------------------------------------------
def _rewrite_mcap(src: Path, dst: Path, **writer_options) -> Path:
    """``src``'s mcap records written again by the ``mcap`` library (chunk size, compression)."""
    mcap_reader = pytest.importorskip("mcap.reader")
    from mcap.writer import Writer
    with open(next(src.glob("*.mcap")), "rb") as f:
        reader = mcap_reader.make_reader(f)
        summary = reader.get_summary()
        messages = [(m.channel_id, m.log_time, m.data) for _, _, m in reader.iter_messages(log_time_order=False)]
    with open(dst, "wb") as f:
        w = Writer(f, **writer_options)
        w.start(profile="ros2", library="test")
        for s in summary.schemas.values():
            w.register_schema(s.name, s.encoding, s.data)
        for c in summary.channels.values():
            w.register_channel(c.topic, c.message_encoding, c.schema_id, c.metadata)
        for seq, (cid, log_time, data) in enumerate(messages):
            w.add_message(cid, log_time, data, log_time, seq)
        w.finish()
    return dst


@pytest.mark.parametrize("options", [{"compression": "zstd", "chunk_size": 20_000}, {"compression": "lz4"},
                                     {"compression": "none", "chunk_size": 5_000}, {"use_chunking": False}],
                         ids=["zstd", "lz4", "small-chunks", "unchunked"])
def test_mcap_compressions_and_layouts(motion, tmp_path, options):
    pytest.importorskip("mcap")
    from mcap.writer import CompressionType
    if "compression" in options:
        options = {**options, "compression": CompressionType[options["compression"].upper()]}
    src = write_bag(tmp_path / "src", _messy_messages(motion))
    f = _rewrite_mcap(src, tmp_path / "x.mcap", **options)
    for got, want in zip(bag_reader.read_imu_arrays(f, IMU), _reference_arrays(src)):
        np.testing.assert_array_equal(got, want)


@pytest.mark.parametrize("layout", ["within-chunks", "across-chunks"])
def test_messages_come_in_rosbags_log_time_order(motion, tmp_path, monkeypatch, layout):
    """Messages come in the bag's log-time order, as rosbags gives them (and as they arrived): a
    copy written after its original in the file but logged before it comes first. Within a chunk
    the reader sorts by log time; where chunks overlap in time (a writer that does not write in
    log-time order) it reads through rosbags."""
    pytest.importorskip("mcap")
    t, gyro, accel = motion
    later = 0 if layout == "within-chunks" else 40
    messages = _plain_messages(motion)
    for k in range(50, t.size - later - 1, 37):
        dup = (IMU, IMU_TYPE, int(round(t[k] * 1e9)) - 5_000_000, imu_cdr(t[k], gyro[k] + 1.0, accel[k]))
        messages.insert(messages.index(next(m for m in messages if m[2] == int(round(t[k + later] * 1e9)))) + 1, dup)
    src = write_bag(tmp_path / "src", messages)
    f = _rewrite_mcap(src, tmp_path / "x.mcap", **({} if later == 0 else {"chunk_size": 30_000}))
    used_rosbags = []
    original = bag_reader._rosbags_batches
    monkeypatch.setattr(bag_reader, "_rosbags_batches", lambda *a: used_rosbags.append(1) or original(*a))
    got = bag_reader.read_imu_arrays(f, IMU)
    assert used_rosbags == ([] if later == 0 else [1])
    monkeypatch.undo()
    want = _reference_arrays(f)
    for g, w in zip(got, want):
        np.testing.assert_array_equal(g, w)
    assert np.all(np.diff(got[1]) >= 0)                                      # log times in order
    copies = np.flatnonzero(np.all(np.isin(got[2], gyro + 1.0), axis=1))
    assert copies.size == len(range(50, t.size - later - 1, 37)) and np.all(got[0][copies] == got[0][copies + 1])


def test_corrupt_mcap_chunk_is_one_clear_error(motion, tmp_path):
    pytest.importorskip("mcap")
    src = write_bag(tmp_path / "src", _plain_messages(motion))
    from mcap.writer import CompressionType
    f = _rewrite_mcap(src, tmp_path / "x.mcap", chunk_size=50_000, compression=CompressionType.NONE)  # with CRCs
    data = bytearray(f.read_bytes())
    at = data.find(_plain_messages(motion)[1000][3])
    assert at > 0
    data[at + 200] ^= 0xFF                                                 # inside message 1000's gyro
    f.write_bytes(bytes(data))
    with pytest.raises(bag_reader.LogFormatError, match=r"damaged mcap chunk at byte \d+ \(CRC mismatch\)"):
        bag_reader.read_imu_arrays(f, IMU)


# -- errors of ukf_batch --input BAG: one line, exit 2, nothing written -------------------------------------
def _bad_bags(motion, tmp_path: Path) -> list[tuple[Path, list[str], str]]:
    t, gyro, accel = motion
    good = [imu_cdr(t[k], gyro[k], accel[k]) for k in range(20)]
    nan = imu_cdr(t[0], [np.nan, 0, 0], accel[0])
    cases = []

    def bag(name, msgs, *extra, phrase):
        cases.append((write_bag(tmp_path / name, [(tp, ty, 1000 + k, raw) for k, (tp, ty, raw) in enumerate(msgs)]),
                      list(extra), phrase))

    bag("no_topic", [("/other", IMU_TYPE, r) for r in good], phrase="expected topic /imu/data_raw in the bag, found "
                                                                     "['/other']")
    bag("wrong_type", [(IMU, MAG_TYPE, mag_cdr(t[k], [0, 0, 0])) for k in range(5)],
        phrase="expected sensor_msgs/msg/Imu, got sensor_msgs/msg/MagneticField")
    bag("one_finite", [(IMU, IMU_TYPE, good[0])] + [(IMU, IMU_TYPE, nan)] * 5,
        phrase="expected at least 2 usable IMU messages, got 1 (5 non-finite)")
    bag("short", [(IMU, IMU_TYPE, r) for r in good[:3]] + [(IMU, IMU_TYPE, good[3][:100])] + [(IMU, IMU_TYPE, good[4])],
        phrase="message 3: expected a serialized sensor_msgs/msg/Imu (plain CDR)")
    bag("encapsulation", [(IMU, IMU_TYPE, r) for r in good[:5]] + [(IMU, IMU_TYPE, b"\x07\x07" + good[5][2:])],
        phrase="message 5: expected a serialized sensor_msgs/msg/Imu (plain CDR), not plain CDR")
    cases.append((tmp_path / "no_topic", ["--imu-topic", "/nope"], "expected topic /nope in the bag"))
    return cases


def test_bad_bags_are_one_line_errors_and_leave_nothing(motion, tmp_path, capsys):
    for bag, extra, phrase in _bad_bags(motion, tmp_path):
        out = tmp_path / f"out_{bag.name}"
        for smooth in ([], ["--smooth"]):
            with pytest.raises(SystemExit) as info:
                batch_main(["--input", str(bag), "--out", str(out), *extra, *smooth])
            err = capsys.readouterr().err
            assert info.value.code == 2, err
            line = assert_one_line_error(err, phrase, str(bag))
            assert "Traceback" not in line
            # no CSV, no temporaries (a bag without the topic fails before the folder is made)
            assert not out.exists() or list(out.iterdir()) == [], list(out.iterdir())


def test_chunks_without_the_topic_are_not_read(motion, tmp_path, monkeypatch):
    """A bag whose other topics fill whole chunks (a camera beside the IMU): the mcap chunk index
    says which chunks hold the IMU topic, and only those are read."""
    t, gyro, accel = motion
    other = [(MAG, MAG_TYPE, 10 ** 9 + k, mag_cdr(1.0 + 1e-3 * k, [1e-6, 0, 0])) for k in range(8000)]
    bag = write_bag(tmp_path / "two", other + _plain_messages(motion))      # mag chunks first, then the IMU
    read = []
    original = bag_reader._chunk_messages
    monkeypatch.setattr(bag_reader, "_chunk_messages", lambda f, c, *a: read.append(c) or original(f, c, *a))
    got = bag_reader.read_imu_arrays(bag, IMU)
    for g, w in zip(got, _reference_arrays(bag)):
        np.testing.assert_array_equal(g, w)
    channels, chunks = bag_reader._mcap_plan(next(bag.glob("*.mcap")), IMU)
    assert 0 < len(read) < len(chunks) and all(c.indexed & channels for c in read)
