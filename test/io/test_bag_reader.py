"""Long bags: ``ukf_batch --input BAG`` reads the bag chunk by chunk (``bag_reader``: the raw CDR
bytes parsed with numpy) and streams it through the filter; its outputs equal those of the
whole-bag path it replaced (rosbags' deserialiser per message, the whole topic in memory) exactly.
Speed and memory: ``benchmarks/long_logs.py --input bag``."""
from __future__ import annotations

import re
from functools import partial
from pathlib import Path

import numpy as np
import pytest
from helpers import assert_one_line_error, si_signals
from helpers import bag_typestore, imu_cdr, IMU_TYPE, mag_cdr, MAG_TYPE, write_bag

from imu_replay_node.sensor import simulator as sim
from imu_replay_node.sensor.logs import SiLog
from imu_replay_node.sensor.stamps import quantize_to_stamps, seconds_from_stamp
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
    message sizes), a NaN sample, a repeated stamp with other values (the first one counts),
    neighbours swapped (header stamps out of order, receive times in order), a big-endian message."""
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
        if k == 500:                                     # same stamp as sample 500, other values: dropped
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


# -- the whole-bag path as it was (the reference) ---------------------------------------------------------
def _reference_arrays(path: Path, topic: str = IMU):
    """``bags.read_imu`` before the chunked reader: rosbags deserialises every message, the whole
    topic in a Python list, then non-finite rows dropped, stable-sorted, repeated stamps dropped."""
    from rosbags.highlevel import AnyReader
    with AnyReader([Path(path)], default_typestore=bag_typestore()) as r:
        conns = [c for c in r.connections if c.topic == topic]
        rows = []
        for conn, _, raw in r.messages(connections=conns):
            m = r.deserialize(raw, conn.msgtype)
            w, a = m.angular_velocity, m.linear_acceleration
            rows.append((seconds_from_stamp(m.header.stamp.sec, m.header.stamp.nanosec), w.x, w.y, w.z, a.x, a.y, a.z))
    data = np.asarray(rows, dtype=float).reshape(-1, 7)
    data = data[np.all(np.isfinite(data), axis=1)]
    data = data[np.argsort(data[:, 0], kind="stable")]
    data = data[np.r_[True, np.diff(data[:, 0]) > 0]]
    return data[:, 0].copy(), np.ascontiguousarray(data[:, 1:4]), np.ascontiguousarray(data[:, 4:7])


def _reference_csv(path: Path, bag: Path, smooth: bool) -> bytes:
    """The CSV ``ukf_batch --input`` wrote before: load_input (the times through ROS stamps), one
    run_filter over the whole log, write_csv."""
    t, gyro, accel = _reference_arrays(bag)
    log = SiLog(path=bag, t=quantize_to_stamps(t), gyro=gyro, accel=accel)
    out = run_filter(log.t, log.gyro, log.accel, load_filter_config(), smooth=smooth)
    write_csv(path, BatchResult(imu=log, accel=log.accel, gyro=log.gyro, output=out))
    return path.read_bytes()


# -- the tests ------------------------------------------------------------------------------------------
def test_read_imu_equals_the_rosbags_deserialiser(bag, motion):
    from ukf_orientation_node.io.bag_reader import read_imu
    want = _reference_arrays(bag)
    # messy: the NaN sample and the repeated stamp are gone, the swapped stamps are sorted back
    assert want[0].size == motion[0].size - bag.name.startswith("messy") and np.all(np.diff(want[0]) > 0)
    log = read_imu(bag, IMU)
    for got, ref in zip((log.t, log.gyro, log.accel), want):
        np.testing.assert_array_equal(got, ref)
    chunks = list(bag_reader.imu_chunks(bag, IMU, chunk=300, window=16))
    assert {c[0].size for c in chunks[:-1]} == {300}
    for got, ref in zip((np.concatenate(c) for c in zip(*chunks)), want):
        np.testing.assert_array_equal(got, ref)


@pytest.mark.parametrize("smooth", [False, True])
def test_ukf_batch_input_bag_writes_the_csv_of_the_whole_bag_path(bag, smooth, tmp_path, capsys):
    want = _reference_csv(tmp_path / "reference.csv", bag, smooth)
    out = tmp_path / "out"
    assert batch_main(["--input", str(bag), "--out", str(out)] + (["--smooth"] if smooth else [])) == 0
    assert (out / f"{bag.name}.csv").read_bytes() == want
    assert sorted(p.name for p in out.iterdir()) == [f"{bag.name}.csv"]            # no temporaries left
    n = len(want.splitlines()) - 1
    assert f"{bag}: {n} samples -> {out / bag.name}.csv" in capsys.readouterr().out


@pytest.mark.parametrize("smooth", [False, True])
def test_streamed_in_chunks_shorter_than_the_bag_gives_the_same_csv(bag, smooth, tmp_path):
    want = _reference_csv(tmp_path / "reference.csv", bag, smooth)
    run = streaming.stream_smoother if smooth else streaming.stream_filter
    kw = {"chunk": 211} if smooth else {}
    summary = bag_reader.stream_imu(bag, IMU, partial(run, config=load_filter_config(), csv_path=tmp_path / "s.csv",
                                                      columns=list(CSV_COLUMNS), **kw), chunk=257, window=8)
    assert summary.samples == len(want.splitlines()) - 1 > 2000
    assert (tmp_path / "s.csv").read_bytes() == want


def test_stamps_too_far_out_of_order_fall_back_to_the_whole_bag(motion, tmp_path, monkeypatch):
    """A message whose stamp is older than samples already handed on cannot be streamed in stamp
    order: imu_chunks says so, and stream_imu starts again from the whole topic, sorted."""
    t, gyro, accel = motion
    monkeypatch.setattr(bag_reader, "RAW_BATCH", 100)     # sqlite3 bags come in batches of this many
    late = 1500                                   # its stamp belongs near the start, it comes in late
    order = list(range(t.size))
    order.insert(late, order.pop(10))
    log_ns = [int(round(t[j] * 1e9)) if j != 10 else int(round(t[late] * 1e9)) + 1 for j in order]
    bag = write_bag(tmp_path / "late", [(IMU, IMU_TYPE, ns, imu_cdr(t[j], gyro[j], accel[j]))
                                         for ns, j in zip(log_ns, order)], storage="sqlite3")
    with pytest.raises(bag_reader.StampsOutOfOrder, match="out of stamp order"):
        for _ in bag_reader.imu_chunks(bag, IMU, chunk=200, window=32):
            pass
    calls = []

    def consume(chunks):
        calls.append(1)
        return streaming.stream_filter(chunks, load_filter_config(), tmp_path / "s.csv", list(CSV_COLUMNS))

    summary = bag_reader.stream_imu(bag, IMU, consume, chunk=200, window=32)
    assert len(calls) == 2 and summary.samples == t.size
    assert (tmp_path / "s.csv").read_bytes() == _reference_csv(tmp_path / "reference.csv", bag, False)
    # within the window the same bag streams at once
    assert len(list(bag_reader.imu_chunks(bag, IMU, chunk=200, window=2000))) == -(-t.size // 200)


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
    """The reader also returns a sensor_msgs/MagneticField topic (t, field in tesla), whole or in
    chunks, from a bag holding both topics interleaved; the IMU topic reads as before."""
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
    chunks = list(bag_reader.magnetic_field_chunks(bag, MAG, chunk=100, window=4))
    assert len(chunks) == -(-t_ref.size // 100)
    np.testing.assert_array_equal(np.concatenate([c[1] for c in chunks]), field_ref)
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
    """Which of two messages with one header stamp counts (the first one) depends on the bag's
    message order, which rosbags gives by log time: a repeated stamp written after its original in
    the file but logged before it is the one kept. Within a chunk the reader sorts by log time; where
    chunks overlap in time (a writer that does not write in log-time order) it reads through rosbags."""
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
    kept_dups = np.count_nonzero(np.all(np.isin(got[1], gyro + 1.0), axis=1))
    assert kept_dups == len(range(50, t.size - later - 1, 37))             # every logged-first copy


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
    with pytest.raises(bag_reader.LogFormatError, match="corrupt mcap chunk at byte .* CRC"):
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
        phrase="expected at least 2 IMU messages with finite values, got 1")
    bag("short", [(IMU, IMU_TYPE, r) for r in good[:3]] + [(IMU, IMU_TYPE, good[3][:100])] + [(IMU, IMU_TYPE, good[4])],
        phrase="message 3: expected a serialized sensor_msgs/msg/Imu (plain CDR)")
    bag("encapsulation", [(IMU, IMU_TYPE, r) for r in good[:5]] + [(IMU, IMU_TYPE, b"\x07\x07" + good[5][2:])],
        phrase="message 5: expected a serialized sensor_msgs/msg/Imu (plain CDR), not plain CDR")
    negative = bytearray(good[6])
    negative[4:12] = np.array([-5, 0], "<i4").tobytes()
    bag("negative_stamp", [(IMU, IMU_TYPE, r) for r in good[:5]] + [(IMU, IMU_TYPE, bytes(negative))],
        phrase="header stamp: time -5.0")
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
            assert list(out.iterdir()) == [], list(out.iterdir())       # no CSV, no temporaries


def test_streaming_stamp_order_equals_the_whole_bag_sort_or_says_it_cannot(monkeypatch):
    """The reordering window, on random batches (many repeated stamps, neighbours out of order,
    NaN rows, a late straggler now and then): what imu_chunks hands on is exactly the whole-bag
    sort (non-finite rows dropped, stable sort, first of each stamp kept) cut into chunks, or it
    raises StampsOutOfOrder, and does so only if a stamp older than one handed on came in."""
    rng = np.random.default_rng(7)
    outcomes = {"streamed": 0, "reordered": 0, "refused": 0}
    for _ in range(400):
        n = int(rng.integers(2, 300))
        t = np.round(np.sort(rng.uniform(0.0, n / 20.0, n)), 1)            # about half the stamps repeat
        order = np.arange(n) + rng.integers(-3, 4, n) * (rng.random(n) < rng.choice([0.0, 0.2]))
        if rng.random() < 0.3:
            order[int(rng.integers(0, n))] += int(rng.integers(60, 300))     # a straggler, arriving late
        t = t[np.argsort(order, kind="stable")]
        gyro, accel = rng.standard_normal((n, 3)), rng.standard_normal((n, 3))
        gyro[rng.random(n) < 0.05, 1] = np.nan
        cuts = np.sort(rng.integers(0, n, int(rng.integers(0, 12))))
        batches = [[c[a:b] for c in (t, gyro, accel)] for a, b in zip(np.r_[0, cuts], np.r_[cuts, n]) if b > a]
        monkeypatch.setattr(bag_reader, "_samples", lambda *a, batches=batches: iter(batches))
        chunk, window = int(rng.integers(1, 40)), int(rng.integers(1, 20))
        try:
            want = bag_reader.read_topic(Path("bag"), IMU, bag_reader.IMU)
        except bag_reader.LogFormatError as exc:
            with pytest.raises(bag_reader.LogFormatError, match=str(exc).split(": ", 2)[-1]):
                list(bag_reader.imu_chunks(Path("bag"), IMU, chunk, window))
            continue
        handed = []
        try:
            for c in bag_reader.imu_chunks(Path("bag"), IMU, chunk, window):
                assert 0 < c[0].size <= chunk
                handed.append(c)
        except bag_reader.StampsOutOfOrder as exc:
            outcomes["refused"] += 1
            seen = np.concatenate([c[0] for c in handed]) if handed else np.empty(0)
            old, last = (float(x) for x in re.findall(r"(\d+\.\d+) s", str(exc)))
            assert old < last == seen.max() and old in t        # a stamp older than one handed on came in
            assert np.all(np.diff(seen) > 0) and np.all(np.isin(seen, want[0]))
            continue
        outcomes["reordered" if np.any(np.diff(t) < 0) else "streamed"] += 1
        for got, w in zip((np.concatenate(c) for c in zip(*handed)), want):
            np.testing.assert_array_equal(got, w)
    assert min(outcomes.values()) > 30, outcomes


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
