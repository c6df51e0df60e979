"""The phone-sensor link (sim/sensor_link.py): record round trips, malformed bytes, a slow reader over real TCP,
and the real-time sim's IMU and camera streams."""
import struct
import threading
import time
import zlib
from functools import partial

import numpy as np
import pytest

from phonepilot.seeds import sensor_rng
from sim.realtime import RealtimeOptions, RealtimeSim
from sim.sensor_link import (MAGIC, ClockRecord, FeatureRecord, HelloRecord, ImageRecord, ImuRecord,
                             RecordParser, SensorClient, SensorLinkError, SensorServer, encode_clock,
                             encode_features, encode_hello, encode_image, encode_imu)


def sample_records():
    rng = np.random.default_rng(3)
    ids = np.arange(7, dtype=np.int64) * 3
    uv = rng.uniform(0, 320, (7, 2))
    desc = rng.integers(0, 256, (7, 32), dtype=np.uint8)
    gray = rng.integers(0, 256, (240, 320), dtype=np.uint8)
    return [encode_hello({"version": 1, "room": "grasp_lab"}), encode_clock(1.5, 1.7e9),
            encode_imu(0.005, [0.1, -0.2, -9.8], [1e-3, 2e-3, -3e-3]), encode_features(0.033, 1, ids, uv, desc),
            encode_features(0.066, 2, ids[:0], uv[:0]), encode_image(0.1, 3, gray)], (ids, uv, desc, gray)


def check_records(out, arrays):
    ids, uv, desc, gray = arrays
    assert [type(r) for r in out] == [HelloRecord, ClockRecord, ImuRecord, FeatureRecord, FeatureRecord,
                                      ImageRecord]
    assert out[0].info == {"version": 1, "room": "grasp_lab"}
    assert out[1] == ClockRecord(1.5, 1.7e9)
    assert out[2].t_capture == 0.005 and np.array_equal(out[2].accel_b, [0.1, -0.2, -9.8])
    assert np.array_equal(out[2].gyro_b, [1e-3, 2e-3, -3e-3])
    f = out[3]
    assert (f.t_capture, f.frame_index) == (0.033, 1) and np.array_equal(f.track_ids, ids)
    assert np.array_equal(f.uv, uv) and np.array_equal(f.descriptors, desc)
    assert len(out[4].track_ids) == 0 and out[4].descriptors is None
    assert out[5].frame_index == 3 and out[5].gray.dtype == np.uint8 and np.array_equal(out[5].gray, gray)


def test_records_round_trip_whole_and_byte_by_byte():
    recs, arrays = sample_records()
    stream = b"".join(recs)
    p = RecordParser()
    check_records(p.feed(stream), arrays)
    p2 = RecordParser()
    out = []
    for i in range(0, len(stream), 997):  # odd chunks, cutting headers and payloads
        out += p2.feed(stream[i:i + 997])
    check_records(out, arrays)
    assert p.errors == p2.errors == 0 and p2.pending_bytes == 0


def test_bad_inputs_to_the_encoders_are_named():
    with pytest.raises(SensorLinkError, match="uv"):
        encode_features(0.0, 0, [1, 2], np.zeros((3, 2)))
    with pytest.raises(SensorLinkError, match="descriptors"):
        encode_features(0.0, 0, [1], np.zeros((1, 2)), np.zeros((1, 16), np.uint8))
    with pytest.raises(SensorLinkError, match="gray"):
        encode_image(0.0, 0, np.zeros((4, 4), np.float32))
    with pytest.raises(SensorLinkError, match="accel_b"):
        encode_imu(0.0, [1, 2], [1, 2, 3])


def test_malformed_bytes_are_counted_skipped_and_the_stream_resyncs():
    recs, arrays = sample_records()
    imu = encode_imu(1.0, [0, 0, -9.81], [0, 0, 0])
    flipped = bytearray(imu)
    flipped[20] ^= 0x40  # payload bit flip: CRC fails
    wrong_len = bytearray(imu)
    wrong_len[8:12] = struct.pack("<I", 12)  # an IMU record is 56 bytes
    unknown = bytearray(MAGIC + bytes([99, 1, 0, 0]) + struct.pack("<I", 4) + b"abcd")
    unknown += struct.pack("<I", zlib.crc32(bytes(unknown)))
    bad_json = bytearray(MAGIC + bytes([1, 1, 0, 0]) + struct.pack("<I", 5) + b"{oops")
    bad_json += struct.pack("<I", zlib.crc32(bytes(bad_json)))
    junk = b"garbage\x00\xffPPS"  # includes a partial magic
    stream = (junk + recs[0] + bytes(flipped) + recs[1] + recs[5][:5000] + recs[2] + bytes(wrong_len) + recs[3]
              + bytes(unknown) + recs[4] + bytes(bad_json) + recs[5])
    p = RecordParser()
    out = p.feed(stream)
    # every good record survives, in order; the truncated image is lost with nothing after it
    kinds = [type(r).__name__ for r in out]
    assert kinds == ["HelloRecord", "ClockRecord", "ImuRecord", "FeatureRecord", "FeatureRecord", "ImageRecord"]
    check_records(out, arrays)
    assert p.errors >= 6 and p.last_error


def test_random_garbage_never_raises():
    rng = np.random.default_rng(0)
    recs, _ = sample_records()
    p = RecordParser()
    good = 0
    for _ in range(200):
        chunk = bytearray(b"".join(recs[1:4]))
        for _ in range(3):
            chunk[int(rng.integers(len(chunk)))] = int(rng.integers(256))
        chunk = bytes(rng.integers(0, 256, int(rng.integers(0, 40)), dtype=np.uint8)) + bytes(chunk)
        good += len(p.feed(chunk))
    assert good > 100 and p.errors > 100  # most records get through, damaged ones are dropped
    p.feed(encode_imu(9.0, [0, 0, 0], [0, 0, 0]))
    assert isinstance(p.feed(encode_clock(1.0, 2.0))[-1], ClockRecord)


def test_truncated_stream_end_is_counted():
    recs, _ = sample_records()
    p = RecordParser()
    p.feed(recs[2] + recs[5][:100])
    p.finish()
    assert p.errors == 1 and "ended inside a record" in p.last_error


def test_slow_reader_drops_frames_first_and_never_blocks_the_writer():
    """A client that does not read: the server keeps publishing (each call returns), drops camera frames,
    keeps IMU records while it can; the reader then gets a consistent stream with IMU in order."""
    gray = np.zeros((240, 320), np.uint8)
    with SensorServer(port=0, hello={"version": 1}, max_buffer_bytes=1 << 18, socket_buffer_bytes=1 << 14) as srv:
        with SensorClient(*srv.address, recv_buffer_bytes=1 << 14) as cli:
            for _ in range(100):
                srv.pump()
                if srv.clients:
                    break
                time.sleep(0.01)
            for k in range(600):  # 3 s of 200 Hz IMU and 30 Hz frames, as fast as possible, nobody reading
                srv.publish_imu(k * 0.005, [0, 0, -9.81], [0, 0, 0])
                if k % 7 == 0:
                    srv.publish_image(k * 0.005, k // 7, gray)
                srv.pump()
            assert srv.frames_dropped > 50 and srv.imu_dropped == 0
            out = []
            for _ in range(500):
                srv.pump()
                out += cli.poll(0.01)
                if sum(isinstance(r, ImuRecord) for r in out) == 600:
                    break
    imu_t = [r.t_capture for r in out if isinstance(r, ImuRecord)]
    assert len(imu_t) == 600 and np.all(np.diff(imu_t) > 0)
    assert isinstance(out[0], HelloRecord) and cli.errors == 0
    frames = [r.frame_index for r in out if isinstance(r, ImageRecord)]
    assert 0 < len(frames) < 86 and np.all(np.diff(frames) > 0)


def test_client_sees_server_close():
    with SensorServer(port=0) as srv:
        cli = SensorClient(*srv.address)
        for _ in range(100):
            srv.pump()
            if srv.clients:
                break
            time.sleep(0.01)
    for _ in range(100):
        cli.poll(0.01)
        if cli.closed:
            break
    assert cli.closed and cli.hello is not None
    cli.close()


def _run_sim_and_read(camera: str, seconds: float, stalled_reader: bool = False):
    """Run the sim in a thread; read its sensor link for ``seconds`` (optionally with a second client that
    connects and never reads). Returns (records, client errors, sensor stats, sim time reached [s])."""
    sim = RealtimeSim(RealtimeOptions(camera=camera, mavlink_port=0, sensor_port=0), partial(sensor_rng, 0))
    runner = threading.Thread(target=sim.run, daemon=True)
    stalled = None
    try:
        runner.start()
        out = []
        if stalled_reader:
            stalled = SensorClient(*sim.sensor_address, recv_buffer_bytes=1 << 14)
        with SensorClient(*sim.sensor_address) as cli:
            t_end = time.monotonic() + seconds
            while time.monotonic() < t_end:
                out += cli.poll(0.05)
            errors = cli.errors
        return out, errors, sim.sensors.stats(), sim.t
    finally:
        sim.stop()
        runner.join(timeout=10.0)
        sim.close()
        if stalled is not None:
            stalled.close()


def test_realtime_sim_streams_imu_at_200_hz_and_landmark_frames_at_30_hz():
    out, errors, _, _ = _run_sim_and_read("landmarks", 3.0)
    assert errors == 0 and isinstance(out[0], HelloRecord)
    cam = out[0].info["camera"]
    assert cam["kind"] == "landmarks" and (cam["width"], cam["height"]) == (320, 240)
    imu = [r for r in out if isinstance(r, ImuRecord)]
    t = np.array([r.t_capture for r in imu])
    assert len(imu) > 200 and np.allclose(np.diff(t), 0.005)  # every sample, in order, 200 Hz on the sim clock
    assert np.allclose(imu[-1].accel_b, [0, 0, -9.81], atol=0.5)  # resting on the pad
    frames = [r for r in out if isinstance(r, FeatureRecord)]
    tf = np.array([r.t_capture for r in frames])
    assert len(frames) > 20 and np.allclose(np.diff(tf), 1 / 30, atol=1.5e-3)
    assert np.all(np.diff([r.frame_index for r in frames]) == 1)
    assert len(frames[-1].track_ids) > 10 and frames[-1].descriptors.shape == (len(frames[-1].track_ids), 32)
    assert np.all((frames[-1].uv >= 0) & (frames[-1].uv <= [320, 240]))
    assert any(isinstance(r, ClockRecord) for r in out)


def test_realtime_sim_streams_rendered_gray_images_and_a_stalled_reader_only_loses_frames():
    """Render camera; a second client never reads: its frames are dropped, the loop keeps the sim clock going
    and the reading client gets its images."""
    out, errors, stats, t_sim = _run_sim_and_read("render", 4.0, stalled_reader=True)
    assert errors == 0 and out[0].info["camera"]["kind"] == "render"
    frames = [r for r in out if isinstance(r, ImageRecord)]
    assert len(frames) > 10 and frames[-1].gray.shape == (240, 320) and frames[-1].gray.dtype == np.uint8
    assert frames[-1].gray.std() > 5  # an image of the room, not a blank
    idx = [r.frame_index for r in frames]
    assert np.all(np.diff(idx) > 0)  # in order (a busy renderer skips captures, never reorders)
    assert sum(isinstance(r, ImuRecord) for r in out) > 200
    assert stats["frames_dropped"] > 5 and stats["imu_dropped"] == 0 and stats["connections"] == 2
    assert t_sim > 2.0  # not stalled by the client that does not read (4 s of wall time; generous)
