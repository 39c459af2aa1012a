"""Replay: the tlog reader (equal to pymavlink, robust to damage) and sitl-ctl replay."""
from __future__ import annotations

import json
import struct
from pathlib import Path

import numpy as np
import pytest
from pymavlink import mavutil
from pymavlink.dialects.v20 import ardupilotmega as mav2

from sitl_ctl.replay.tlog import TlogReader, TlogWriter, read_tlog

T0_US = 1_700_000_000_000_000  # an epoch stamp, as MAVProxy writes


@pytest.fixture(params=["jit", "python"])
def engine(request, monkeypatch):
    """Run a reader test on the compiled scanner and on its Python reference."""
    import sitl_ctl.replay.tlog as tlog_mod

    monkeypatch.setattr(tlog_mod, "JIT_ENABLED", request.param == "jit")
    return request.param


def _messages(k: int):
    """A mix: plain, with arrays, with strings, trimmed zero tails, v2-only ids."""
    return [
        mav2.MAVLink_highres_imu_message(k * 2500, 0.1, 0.2, -9.8, 0.01, -0.02, 0.03, 0.2, 0.0, 0.4,
                                         1013.0, 0.0, 0.0, 20.0, 0x1FFF),
        mav2.MAVLink_attitude_quaternion_message(k, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, [0.0, 0.0, 0.0, 0.0]),
        mav2.MAVLink_attitude_message(k, 0.01, -0.02, 1.5, 0.0, 0.0, 0.0),  # zeros at the tail: trimmed
        mav2.MAVLink_rc_channels_message(k, 8, *([1500] * 18), 255),
        mav2.MAVLink_statustext_message(6, b"replay test", 0, 0),
        mav2.MAVLink_servo_output_raw_message(k, 0, 1290, 1291, 1292, 1293, 0, 0, 0, 0),
        mav2.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3),
    ]


def _write_log(path, rows: int = 60, v1_every: int = 0):
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav1 = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    mav1.WIRE_PROTOCOL_VERSION = "1.0"
    frames = []
    with TlogWriter(path) as w:
        for k in range(rows):
            for j, m in enumerate(_messages(k)):
                t = T0_US + k * 10_000 + j
                use_v1 = v1_every and (k % v1_every == 0) and m.id < 256
                buf = m.pack(mav1, force_mavlink1=True) if use_v1 else m.pack(mav)
                w.write_frame(t, buf)
                frames.append((t, bytes(buf)))
    return frames


def _pymavlink_all(path):
    c = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    out = []
    while True:
        m = c.recv_msg()
        if m is None:
            break
        if m.get_type() != "BAD_DATA":
            out.append(m)
    c.close()
    return out


def test_reader_decodes_exactly_what_pymavlink_decodes(tmp_path, engine):
    path = tmp_path / "mix.tlog"
    _write_log(path, rows=40, v1_every=3)
    ours, stats = read_tlog(path)
    theirs = _pymavlink_all(path)
    assert len(ours) == len(theirs) == 40 * 7 == stats.frames
    for (t, a), b in zip(ours, theirs):
        assert a.get_type() == b.get_type()
        # pymavlink switches to its MAVLink 1 dialect when the file starts with a v1 frame,
        # and that one has no extension fields; ours keeps the v2 dialect (extensions = 0).
        da, db = a.to_dict(), b.to_dict()
        assert {k: da[k] for k in db} == db
        assert all(not np.any(da[k]) for k in set(da) - set(db))
        assert bytes(a.get_msgbuf()) == bytes(b.get_msgbuf())
        assert (a.get_srcSystem(), a.get_srcComponent(), a.get_seq()) == (b.get_srcSystem(), b.get_srcComponent(), b.get_seq())
        assert t == pytest.approx(b._timestamp, abs=1e-6)
    assert stats.bad_frames == 0 and stats.clock_jumps == 0 and stats.gaps == 0


def test_time_is_the_stamp_over_1e6_exactly(tmp_path, engine):
    path = tmp_path / "t.tlog"
    frames = _write_log(path, rows=5)
    ours, _ = read_tlog(path)
    assert [t for t, _ in ours] == [t_us / 1e6 for t_us, _ in frames]


def test_type_filter_decodes_only_those_but_counts_all(tmp_path, engine):
    path = tmp_path / "f.tlog"
    _write_log(path, rows=10)
    r = TlogReader(path, types=["ATTITUDE", "HIGHRES_IMU"])
    got = list(r)
    assert {m.get_type() for _, m in got} == {"ATTITUDE", "HIGHRES_IMU"} and len(got) == 20
    assert r.stats.frames == 70 and r.stats.by_type["STATUSTEXT"] == 10
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        TlogReader(path, types=["NOT_A_MESSAGE"])


def test_header_only_types_keep_their_place_and_header(tmp_path, engine):
    from sitl_ctl.replay.tlog import FrameHeader

    path = tmp_path / "h.tlog"
    _write_log(path, rows=12, v1_every=4)
    full = list(TlogReader(path, types=["ATTITUDE", "HIGHRES_IMU", "RC_CHANNELS"]))
    r = TlogReader(path, types=["ATTITUDE", "HIGHRES_IMU"], header_only=["RC_CHANNELS", "HIGHRES_IMU"])
    got = list(r)
    assert [t for t, _ in got] == [t for t, _ in full]
    for (_, a), (_, b) in zip(got, full):
        assert a.get_type() == b.get_type()
        assert (a._header.srcSystem, a.get_srcSystem(), a.get_srcComponent(), a.get_seq(), a.get_msgId()) == \
            (b._header.srcSystem, b.get_srcSystem(), b.get_srcComponent(), b.get_seq(), b.get_msgId())
        assert isinstance(a, FrameHeader) == (b.get_type() != "ATTITUDE")
    assert r.stats.frames == 12 * 7 and r.stats.by_type["RC_CHANNELS"] == 12
    with pytest.raises(ValueError, match="NOT_A_MESSAGE"):
        TlogReader(path, header_only=["NOT_A_MESSAGE"])



def test_header_runs_hold_the_header_only_frames_in_order(tmp_path, engine):
    """header_runs=True: the same walk, with each run of consecutive header-only frames as
    one HeaderRun of their stamps, source systems and ids (MAVLink 1 frames among them)."""
    from sitl_ctl.replay.tlog import FrameHeader, HeaderRun

    path = tmp_path / "r.tlog"
    _write_log(path, rows=40, v1_every=3)
    kw = dict(types=["ATTITUDE"], header_only=["RC_CHANNELS", "HIGHRES_IMU"])
    frames = list(TlogReader(path, **kw))
    flat, runs = [], 0
    for t, m in TlogReader(path, header_runs=True, **kw):
        if type(m) is HeaderRun:
            runs += 1
            assert t == m.t_s[-1] and len(m) == len(m.src_systems) == len(m.msg_ids) > 0
            flat += [("h", ts, s, i) for ts, s, i in zip(m.t_s, m.src_systems, m.msg_ids)]
        else:
            flat.append(("m", t, m.get_srcSystem(), m.get_msgId()))
    want = [("h" if type(m) is FrameHeader else "m", t, m.get_srcSystem(), m.get_msgId()) for t, m in frames]
    assert flat == want and runs >= 40 and sum(k == "h" for k, *_ in want) >= 80
    assert {s for k, _, s, _ in want if k == "h"} >= {1}

def test_replay_reads_the_imu_messages_the_pipeline_drops_as_headers_only(tmp_path, monkeypatch):
    """The ArduCopter SITL log's first seconds: RAW_IMU and SCALED_IMU2 are dropped by the
    autopilot estimator's pipeline (it reads SCALED_IMU); read as headers only, the replay
    is the one that decodes them: the same rows, commands and counts."""
    from sitl_ctl.bench import SITL_LOG
    from sitl_ctl.replay.engine import replay_file
    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig

    assert Pipeline(PipelineConfig()).dropped_types() == {"RAW_IMU", "HIGHRES_IMU", "SCALED_IMU2", "SCALED_IMU3"}
    assert Pipeline(PipelineConfig(estimator="ecf")).dropped_types() == set()  # imu "auto": the first in the log
    assert Pipeline(PipelineConfig(estimator="ecf", imu="RAW_IMU")).dropped_types() == \
        {"SCALED_IMU", "HIGHRES_IMU", "SCALED_IMU2", "SCALED_IMU3"}
    path = tmp_path / "sitl_head.tlog"
    path.write_bytes(SITL_LOG.read_bytes()[:400_000])
    runs = []
    for dropped in (None, frozenset()):
        if dropped is not None:  # every message decoded, as before the pipeline said what it drops
            monkeypatch.setattr(Pipeline, "dropped_types", lambda self: dropped)
        res = replay_file(path, ticks="rate", rate_hz=100.0, keep_log=True)
        runs.append((res.pop("_runlog").arrays(), {k: v for k, v in res.items() if "wall" not in k
                                                     and "realtime" not in k and k not in ("first_tick_s", "msgs_per_s")}))
    (rows_a, sum_a), (rows_b, sum_b) = runs
    assert sum_a == sum_b and sum_a["ticks"] > 300 and sum_a["decoded_messages"] > 2 * sum_a["ticks"]
    assert rows_a.keys() == rows_b.keys()
    for k in rows_a:
        np.testing.assert_array_equal(rows_a[k], rows_b[k], err_msg=k)


def _corrupt(frames, edits):
    """Rebuild the file bytes from (t_us, frame) records with per-record edits applied."""
    out = bytearray()
    for idx, (t, buf) in enumerate(frames):
        rec = bytearray(struct.pack(">Q", t) + buf)
        rec = edits.get(idx, lambda r: r)(rec)
        out += rec
    return bytes(out)


def test_bad_crc_junk_truncation_are_counted_and_skipped(tmp_path, engine):
    frames = _write_log(tmp_path / "clean.tlog", rows=30)
    n = len(frames)

    def flip_payload(r):
        r[8 + 12] ^= 0x55  # inside the payload: the CRC no longer matches
        return r

    def bad_crc(r):
        r[-1] ^= 0xFF
        return r

    def junk_after(r):
        return r + bytes([0xFD, 0x20, 0x00, 0x13, 0xFE, 0x07, 0x99] * 5)  # magic bytes as bait

    def torn(r):
        return r[:len(r) // 2]

    data = _corrupt(frames, {5: flip_payload, 17: bad_crc, 40: junk_after, n - 1: torn})
    r = TlogReader(data)
    got = list(r)
    st = r.stats
    assert st.bad_crc == 2
    assert st.resyncs == 1 and st.skipped_bytes >= 35
    assert st.truncated == 1
    assert st.bad_frames == 4
    # Every other record comes through, in order.
    assert len(got) == n - 3 == st.frames
    expect = [t / 1e6 for i, (t, _) in enumerate(frames) if i not in (5, 17, n - 1)]
    assert [t for t, _ in got] == expect


def test_torn_header_in_the_middle_resyncs_to_the_next_record(tmp_path, engine):
    frames = _write_log(tmp_path / "c.tlog", rows=10)

    def cut(r):
        return r[:11]  # stamp + 3 header bytes, then the next record starts

    r = TlogReader(_corrupt(frames, {20: cut}))
    got = list(r)
    assert len(got) == len(frames) - 1
    assert r.stats.bad_frames == 1


def test_clock_jumps_and_gaps_are_counted_and_replay_time_is_monotonic(tmp_path, engine):
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    from sitl_ctl.replay.tlog import CLOCK_STEP_RECORDS as N

    back = [1_000 * (k + 1) for k in range(N + 2)]  # the clock stepped back ~2 s: a stream from 1 ms on
    stamps = [0, 10_000, 20_000, 2_020_000,  # a 2 s gap
              2_030_000, *back, 7_200_000_000_000]  # and forward two hours
    data = b"".join(struct.pack(">Q", T0_US + s) + bytes(mav2.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(mav))
                    for i, s in enumerate(stamps))
    r = TlogReader(data, gap_s=0.5, clock_jump_s=60.0)
    t = np.array([t for t, _ in r])
    assert len(t) == len(stamps)
    assert r.stats.gaps == 1  # the 2 s silence; the forward jump is replayed as gap_s, not counted twice
    assert r.stats.clock_jumps == 2
    assert r.stats.late == N - 1  # the step is seen at its N-th record; until then they are late
    assert np.all(np.diff(t) >= 0)  # the jumps are all far beyond back_tolerance_s
    # after the step the clock follows the new stamps: 2 ms more, then the forward jump as gap_s
    assert r.stats.log_duration_s == pytest.approx(2.030 + (back[-1] - back[N - 1]) / 1e6 + 0.5, abs=1e-6)


def test_out_of_order_records_are_late_not_a_longer_log(engine):
    """A shuffled file: every stamp present, in random order. The replay clock is the newest
    stamp so far; out-of-order records neither move it back nor stretch it."""
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    rng = np.random.default_rng(3)
    stamps = rng.permutation(np.arange(4000) * 25_000)  # 100 s at 40 Hz, shuffled
    data = b"".join(struct.pack(">Q", T0_US + int(s)) + bytes(mav2.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(mav))
                    for i, s in enumerate(stamps))
    r = TlogReader(data)
    t = np.array([t for t, _ in r])
    assert len(t) == len(stamps) and np.all(t[1:] >= np.maximum.accumulate(t)[:-1] - 0.1 - 1e-6)
    assert r.stats.log_duration_s <= 100.0 and r.stats.late > 3000
    assert r.stats.clock_jumps <= 2  # a forward step beyond clock_jump_s early on, at most
    # a few stray late records in a steady stream: late, the stream's stamps kept exactly
    good = [k * 10_000 for k in range(50)]
    stamps = good[:20] + [5_000, 15_000, 2_000] + good[20:]
    data = b"".join(struct.pack(">Q", T0_US + s) + bytes(mav2.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(mav))
                    for i, s in enumerate(stamps))
    r = TlogReader(data)
    got = [t for t, _ in r]
    assert got[:20] + got[23:] == [(T0_US + s) / 1e6 for s in good] and got[20:23] == [got[19]] * 3
    assert (r.stats.late, r.stats.clock_jumps, r.stats.log_duration_s) == (3, 0, pytest.approx(0.49, abs=1e-6))


def test_small_backward_steps_are_kept_as_stamped(engine):
    """A fly tlog stamps a command with its tick's wake time, before the messages read in
    that tick: those stamps must come back exactly (they are the tick times)."""
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    stamps = [0, 10_000, 9_800, 20_000, 19_950, 30_000]
    data = b"".join(struct.pack(">Q", T0_US + s) + bytes(mav2.MAVLink_attitude_message(i, 0, 0, 0, 0, 0, 0).pack(mav))
                    for i, s in enumerate(stamps))
    r = TlogReader(data)
    assert [t for t, _ in r] == [(T0_US + s) / 1e6 for s in stamps]
    assert r.stats.out_of_order == 2 and r.stats.clock_jumps == 0


def test_unknown_message_id_is_skipped_not_fatal(engine):
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    good = bytes(mav2.MAVLink_attitude_message(1, 0, 0, 0, 0, 0, 0).pack(mav))
    # A well-formed v2 frame with message id 0xABCDEF (no such message), arbitrary CRC.
    unk = bytes([0xFD, 3, 0, 0, 7, 1, 1, 0xEF, 0xCD, 0xAB, 1, 2, 3, 0x12, 0x34])
    data = b"".join(struct.pack(">Q", T0_US + i) + f for i, f in enumerate([good, unk, good]))
    r = TlogReader(data)
    assert len(list(r)) == 2 and r.stats.unknown == 1 and r.stats.bad_frames == 0


@pytest.mark.parametrize("seed", range(6))
def test_random_damage_never_crashes(tmp_path, engine, seed):
    rng = np.random.default_rng(seed)
    frames = _write_log(tmp_path / f"r{seed}.tlog", rows=30)
    data = bytearray(b"".join(struct.pack(">Q", t) + f for t, f in frames))
    for _ in range(40):  # flip, delete and insert random bytes
        k = int(rng.integers(0, len(data)))
        op = rng.integers(0, 3)
        if op == 0:
            data[k] ^= int(rng.integers(1, 256))
        elif op == 1:
            del data[k:k + int(rng.integers(1, 20))]
        else:
            data[k:k] = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
    data = data[: int(len(data) * 0.97)]  # and cut the tail
    r = TlogReader(bytes(data))
    got = list(r)
    st = r.stats
    assert st.bad_frames > 0
    assert len(got) == st.frames
    assert len(got) >= len(frames) // 3  # damage is local: most records survive
    t = np.array([x for x, _ in got])
    assert np.all(t[1:] >= np.maximum.accumulate(t)[:-1] - 0.1)  # monotone up to back_tolerance_s


@pytest.mark.parametrize("seed", range(8))
def test_compiled_scanner_equals_the_python_reference(tmp_path, seed):
    """Same messages, same stamps, same counters, on logs damaged at random."""
    rng = np.random.default_rng(100 + seed)
    frames = _write_log(tmp_path / "e.tlog", rows=25, v1_every=4)
    data = bytearray(b"".join(struct.pack(">Q", t) + f for t, f in frames))
    for _ in range(int(rng.integers(0, 30))):
        k = int(rng.integers(0, len(data)))
        op = rng.integers(0, 4)
        if op == 0:
            data[k] ^= int(rng.integers(1, 256))
        elif op == 1:
            del data[k:k + int(rng.integers(1, 20))]
        elif op == 2:
            data[k:k] = rng.integers(0, 256, int(rng.integers(1, 30)), dtype=np.uint8).tobytes()
        else:  # a wild stamp: far future, past, or beyond 2**63
            data[k:k + 8] = rng.integers(0, 256, 8, dtype=np.uint8).tobytes()
    runs = {}
    for engine in ("jit", "python"):
        r = TlogReader(bytes(data), engine=engine)
        runs[engine] = ([(t, m.get_type(), bytes(m.get_msgbuf())) for t, m in r], r.stats.to_dict())
    assert runs["jit"][0] == runs["python"][0]
    assert runs["jit"][1] == runs["python"][1]


def test_empty_and_tiny_files(engine, tmp_path):
    r = TlogReader(b"")
    assert list(r) == [] and r.stats.frames == 0 and r.stats.bad_frames == 0
    r = TlogReader(b"\x00\x01\x02")
    assert list(r) == [] and r.stats.truncated == 1


# ---------------------------------------------------------------------------------------
# sitl-ctl replay on a real session's tlog: the replayed commands equal the recorded ones
# ---------------------------------------------------------------------------------------


class _Flight:
    def __init__(self, d: dict):
        self.tlog, self.ticks, self.end_reason, self.detail = d["tlog"], d["ticks"], d["end_reason"], d["end_detail"]


def _fly(tmp_path, time_base: str, controller: str = "two-step", output: str = "angles", seconds: float = 1.5):
    """A short ``sitl-ctl fly`` session against the embedded vehicle (its own process, real
    TCP MAVLink, the runtime's loop), run as the command a user types, in a subprocess with
    a hard timeout: a session that hangs fails this test instead of hanging the suite (the
    session takes SIGTERM for itself, so only SIGKILL ends it)."""
    import subprocess
    import sys

    jpath = tmp_path / "fly.json"
    cmd = [sys.executable, "-m", "sitl_ctl.cli", "fly", "--duration", str(seconds), "--log-dir", str(tmp_path / "fly"),
           "--controller", controller, "--output", output, "--trajectory", "circle", "--json", str(jpath),
           "--lockstep" if time_base == "lockstep" else "--no-lockstep"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=240)  # SIGKILL on timeout
    except subprocess.TimeoutExpired as exc:
        raise AssertionError(f"sitl-ctl fly did not finish in 240 s: {exc.stdout} {exc.stderr}") from None
    assert jpath.exists(), f"sitl-ctl fly wrote no summary (rc {proc.returncode}): {proc.stdout} {proc.stderr}"
    res = _Flight(json.loads(jpath.read_text()))
    assert res.end_reason == "duration", res.detail
    return res


@pytest.fixture(scope="module")
def lockstep_fly(tmp_path_factory):
    return _fly(tmp_path_factory.mktemp("lockstep"), "lockstep")


def _check_identical(res, out):
    assert out["ticks_mode"] == "recorded" and out["session"] is not None
    assert out["recorded_commands"] == res.ticks > 50
    assert out["tick_errors"] == 0, out["first_tick_error"]
    assert out["commands_equal"] == out["recorded_commands"], out["first_difference"]
    assert out["max_abs_command_diff"] == 0.0
    assert out["bad_frames"] == 0


def test_replay_of_a_lockstep_fly_session_reproduces_every_command(lockstep_fly):
    from sitl_ctl.replay.engine import replay_file

    _check_identical(lockstep_fly, replay_file(lockstep_fly.tlog))


@pytest.mark.slow
def test_replay_of_a_wall_clock_fly_session_reproduces_every_command(tmp_path):
    """On the wall clock the tick times are the tlog stamps of the commands (the session
    stamps each command with its tick's wake time, possibly before the messages read in
    that tick: out-of-order stamps the reader keeps as they are). Rates output, four-step."""
    from sitl_ctl.replay.engine import replay_file

    res = _fly(tmp_path, "wall", controller="four-step", output="rates")
    out = replay_file(res.tlog)
    _check_identical(res, out)


def test_replay_with_another_controller_differs_and_says_by_how_much(lockstep_fly):
    from sitl_ctl.replay.engine import replay_file

    out = replay_file(lockstep_fly.tlog, overrides={"controller": "se3"})
    assert out["recorded_commands"] == lockstep_fly.ticks
    assert out["commands_equal"] < out["recorded_commands"]
    assert out["max_abs_command_diff"] > 0  # µs of stick


def test_replay_cli_json_plot_and_save_on_a_damaged_fly_log(tmp_path, lockstep_fly):
    import shutil

    from click.testing import CliRunner

    from sitl_ctl import runlog
    from sitl_ctl.cli import main

    data = bytearray(open(lockstep_fly.tlog, "rb").read())
    ends, i = [], 0  # ends of the clean file's records that are not commands
    while i < len(data):
        hdr = 10 if data[i + 8] == 0xFD else 6
        sig = 13 if hdr == 10 and data[i + 10] & 1 else 0
        msgid = data[i + 8 + 7] if hdr == 10 else data[i + 8 + 5]
        i += 8 + hdr + data[i + 9] + 2 + sig
        if msgid not in (70, 82):  # a lost command would lose its tick (see replay's docstring)
            ends.append(i)
    data[ends[len(ends) // 2] - 1] ^= 0xFF  # a bad CRC mid-log
    data = data[:-7]  # and a torn last record
    (tmp_path / "fly").mkdir()
    shutil.copy(Path(lockstep_fly.tlog).with_name("session.json"), tmp_path / "fly" / "session.json")
    bad = tmp_path / "fly" / "flight.tlog"
    bad.write_bytes(bytes(data))
    jpath, npz, figs = tmp_path / "r.json", tmp_path / "r.npz", tmp_path / "figs"
    r = CliRunner().invoke(main, ["replay", str(bad), "--json", str(jpath), "--save", str(npz),
                                  "--plot", str(figs)])
    assert r.exit_code == 0, r.output
    j = json.loads(jpath.read_text())
    for key in ("messages", "bad_frames", "log_duration_s", "wall_s", "realtime_factor", "commands",
                "max_abs_command_diff"):
        assert key in j
    assert j["bad_frames"] >= 2 and j["reader"]["truncated"] == 1
    assert j["messages"] > 100 and j["commands"] > 50
    arrays, meta = runlog.load(npz)
    assert len(arrays["t_s"]) == j["commands"] and "rec.command" in arrays
    assert (figs / "tracking.png").exists() and (figs / "replayed_vs_recorded.png").exists()
    assert meta["command_fields"][0] == "ch1 (µs)"
    np.testing.assert_array_equal(arrays["command"], arrays["rec.command"])  # exact, also in the log


def test_replay_of_an_autopilot_log_ticks_at_the_rate_and_logs_its_attitude(tmp_path):
    from sitl_ctl import runlog
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 3.0)
    out = replay_file(path, overrides={"controller": "cascade"}, rate_hz=50.0, keep_log=True)
    assert out["ticks_mode"] == "rate"
    assert out["recorded_commands"] == 0 and out["max_abs_command_diff"] is None
    assert 145 <= out["commands"] <= 150  # 50 Hz over the ~3 s after the first attitude + position
    log = out["_runlog"].arrays()
    np.testing.assert_allclose(np.diff(log["t_s"]), 0.02, atol=1e-6)
    assert np.isfinite(log["ap.q"]).all()
    # the autopilot estimator hands the controller the autopilot's own attitude: no difference
    assert out["attitude_vs_autopilot_deg"]["max"] < 1e-3


def test_gcs_log_without_quaternion_or_local_position_is_replayed_from_derived_streams(tmp_path):
    """ArduPilot's stream groups (what MAVProxy records) carry ATTITUDE and
    GLOBAL_POSITION_INT; the replay derives the pipeline's ATTITUDE_QUATERNION (2.28) and
    LOCAL_POSITION_NED (flat earth about the first fix) from them."""
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    path = tmp_path / "gcs.tlog"
    synthetic_tlog(path, 4.0, att_hz=10.0, streams="gcs")
    out = replay_file(path, overrides={"controller": "cascade"}, rate_hz=20.0, keep_log=True)
    assert set(out["derived_streams"]) == {"ATTITUDE_QUATERNION", "LOCAL_POSITION_NED"}
    assert out["derived_streams"]["ATTITUDE_QUATERNION"]["messages"] == 40
    assert not out["never_ready"] and out["commands"] >= 75 and out["tick_errors"] == 0
    log = out["_runlog"].arrays()
    # positions: the circle of synthetic_tlog, relative to its first point, to ~1 cm (1e-7 deg)
    w = 2 * np.pi / 20.0
    t = log["t_vehicle_s"]
    circle = np.stack([np.cos(w * t) - 1.0, np.sin(w * t), np.zeros_like(t)], axis=1)
    np.testing.assert_allclose(log["p_ned_m"], circle, atol=0.02)
    # attitude: (2.28) of the logged Euler angles, equal to the autopilot's own
    assert out["attitude_vs_autopilot_deg"]["max"] < 1e-4
    q0 = euler_to_q(float(log["euler_rad"][0, 0]), float(log["euler_rad"][0, 1]), float(log["euler_rad"][0, 2]))
    assert abs(abs(float(np.dot(q0, log["q"][0]))) - 1.0) < 1e-9


def test_log_without_what_the_pipeline_needs_says_so(tmp_path):
    from click.testing import CliRunner

    from sitl_ctl.cli import main

    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    with TlogWriter(tmp_path / "hb.tlog") as w:
        for k in range(20):
            w.write_msg(T0_US + k * 100_000, mav2.MAVLink_heartbeat_message(2, 3, 81, 0, 4, 3), mav)
    r = CliRunner().invoke(main, ["replay", str(tmp_path / "hb.tlog")])
    assert r.exit_code == 0, r.output
    assert "never had what it needs" in r.output and "ATTITUDE_QUATERNION" in r.output and "HEARTBEAT" in r.output


def test_attitude_difference_is_the_rotation_angle():
    from sitl_ctl.frames import euler_to_q
    from sitl_ctl.replay.engine import attitude_difference_deg

    q = np.array([euler_to_q(0.1, -0.2, 1.0), euler_to_q(0.0, 0.0, 3.0)])
    q_ap = np.array([euler_to_q(0.1, -0.2, 1.0 + np.radians(2.0)), -euler_to_q(0.0, 0.0, 3.0)])
    d = attitude_difference_deg(q, q_ap)
    assert d["max"] == pytest.approx(2.0, abs=1e-9) and d["n"] == 2
    assert d["rms"] == pytest.approx(np.sqrt(2.0), abs=1e-9)


def test_replay_cli_errors_are_clear(tmp_path):
    from click.testing import CliRunner

    from sitl_ctl.cli import main

    p = tmp_path / "x.tlog"
    p.write_bytes(b"")
    r = CliRunner().invoke(main, ["replay", str(p), "--controller", "no-such-law"])
    assert r.exit_code != 0 and "no-such-law" in r.output and "Traceback" not in r.output
    r = CliRunner().invoke(main, ["replay", str(tmp_path / "missing.tlog")])
    assert r.exit_code != 0 and "does not exist" in r.output


def test_decoded_message_internals_match_pymavlink(tmp_path):
    """_payload and _crc as MAVLink.decode sets them (tools may read them)."""
    path = tmp_path / "p.tlog"
    _write_log(path, rows=3)
    ours, _ = read_tlog(path)
    theirs = _pymavlink_all(path)
    for (_t, a), b in zip(ours, theirs):
        assert bytes(a._payload) == bytes(b._payload) and a._crc == b._crc
        assert vars(a._header) == vars(b._header)


def test_garbled_but_crc_valid_values_never_crash_the_replay(tmp_path):
    """NaN, infinities and extremes in every field the pipeline reads, in good frames."""
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    rng = np.random.default_rng(11)
    path = tmp_path / "g.tlog"
    synthetic_tlog(path, 1.0)
    frames = list(TlogReader(path))
    mav = mav2.MAVLink(None, srcSystem=1, srcComponent=1)
    bad_floats = [np.nan, np.inf, -np.inf, 1e38, -1e38, 0.0]
    with TlogWriter(path) as w:
        for k, (t, m) in enumerate(frames):
            t_us = int(round(t * 1e6))
            w.write_msg(t_us, m, mav)
            if k % 7 == 0:
                f = [float(rng.choice(bad_floats)) for _ in range(7)]
                w.write_msg(t_us, mav2.MAVLink_attitude_quaternion_message(k, *f[:4], *f[4:7], [0, 0, 0, 0]), mav)
                w.write_msg(t_us, mav2.MAVLink_local_position_ned_message(k, *f[:6]), mav)
                w.write_msg(t_us, mav2.MAVLink_scaled_imu_message(k, *(int(x) for x in rng.integers(-32768, 32767, 9))), mav)
                w.write_msg(t_us, mav2.MAVLink_rc_channels_message(k, 18, *(int(x) for x in rng.integers(0, 65536, 18)), 255),
                        mav)
                w.write_msg(t_us, mav2.MAVLink_gps_raw_int_message(k, 3, *(int(x) for x in rng.integers(-2**31, 2**31 - 1, 3)),
                                                               100, 100, 0, 0, 12), mav)
    for output in ("angles", "rates", "motors"):
        out = replay_file(path, overrides={"controller": "cascade", "output": output}, rate_hz=50.0)
        assert out["messages"] > len(frames)
        assert out["commands"] + out["tick_errors"] > 0


def test_replay_of_a_shuffled_log_is_bounded_by_its_data(tmp_path):
    """The records of an autopilot's log in random order, ticked at 100 Hz: the ticks are
    those of the log's span at most, not of a clock unwrapped into hours."""
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 20.0)
    frames, _ = _records(path.read_bytes())
    order = np.random.default_rng(5).permutation(len(frames))
    shuffled = tmp_path / "shuffled.tlog"
    shuffled.write_bytes(b"".join(frames[k] for k in order))
    out = replay_file(shuffled, ticks="rate", rate_hz=100.0)
    assert out["messages"] == len(frames) and out["reader"]["late"] > len(frames) // 2
    assert out["log_duration_s"] <= 20.0 and out["ticks"] <= 2001


def test_replay_ticks_stop_in_a_silence_of_the_vehicle(tmp_path):
    """rate mode: a vehicle silent for 50 s (under clock_jump_s, so no clock jump) gets no
    ticks in between: the ticks are bounded by the data present."""
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    a, b = tmp_path / "a.tlog", tmp_path / "b.tlog"
    synthetic_tlog(a, 2.0)
    synthetic_tlog(b, 2.0)
    fa, _ = _records(a.read_bytes())
    fb, _ = _records(b.read_bytes())
    late = [struct.pack(">Q", struct.unpack(">Q", f[:8])[0] + 52_000_000) + f[8:] for f in fb]
    joined = tmp_path / "joined.tlog"
    joined.write_bytes(b"".join(fa + late))
    out = replay_file(joined, ticks="rate", rate_hz=100.0)
    assert out["reader"]["clock_jumps"] == 0 and out["log_duration_s"] > 50.0
    assert out["ticks"] <= 2 * (200 + 51) and out["ticks_skipped"] > 4900


@pytest.mark.parametrize("content", [b"\x89PNG\r\n\x1a\n" + bytes(range(256)) * 40, bytes(20000),
                                     np.random.default_rng(1).integers(0, 256, 50000, dtype=np.uint8).tobytes()])
def test_replay_refuses_a_file_without_a_mavlink_frame(tmp_path, content):
    from click.testing import CliRunner

    from sitl_ctl.cli import main

    p = tmp_path / "not.tlog"
    p.write_bytes(content)
    for extra in ([], ["--compare-pymavlink"], ["--ticks", "rate", "--rate", "100"]):
        r = CliRunner().invoke(main, ["replay", str(p), *extra])
        assert r.exit_code == 1 and "no MAVLink frame" in r.output and "Traceback" not in r.output


def test_replay_reports_progress_on_long_files(tmp_path):
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 5.0)
    seen = []
    out = replay_file(path, ticks="rate", rate_hz=100.0, progress=seen.append, progress_every_s=0.0)
    assert len(seen) >= out["messages"] // 1024 - 1 and seen
    fr = [p["fraction"] for p in seen]
    assert all(0.0 < f <= 1.0 for f in fr) and fr == sorted(fr)
    assert [p["messages"] for p in seen] == sorted(p["messages"] for p in seen)


def _records(buf: bytes):
    """Split a clean tlog into its records (stamp + frame bytes)."""
    r = TlogReader(buf, types=None)
    out, i = [], 0
    for _t, m in r:
        n = 8 + len(m.get_msgbuf())
        out.append(buf[i:i + n])
        i += n
    assert i == len(buf)
    return out, r.stats


def test_replay_on_ecf_reports_our_attitude_against_the_autopilots(tmp_path):
    """The engine's report on a short autopilot log (no SIMSTATE): against the autopilot's
    ATTITUDE_QUATERNION only; nothing judged before the filter's first 5 s."""
    from sitl_ctl.replay.engine import replay_file, synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 7.0)
    acc = replay_file(path, overrides={"estimator": "ecf"}, rate_hz=20.0)["attitude_accuracy"]
    a = acc["vs_autopilot"]
    assert a["source"] == "ATTITUDE_QUATERNION" and acc["imu"] == "SCALED_IMU"
    assert 50 < a["n"] < 250 and a["duration_s"] < 2.0  # ~1.8 s at 100 Hz after the 5 s skip
    assert acc["vs_simstate"] is None and acc["autopilot_vs_simstate"] is None


def test_attitude_accuracy_figure_draws_what_it_is_given(tmp_path):
    from sitl_ctl.plot import plot_attitude_accuracy

    t = np.linspace(0.0, 10.0, 200)
    z = np.zeros((200, 3))
    d = np.column_stack([0.01 * np.sin(t), 0.02 * np.cos(t), np.full(200, 0.05)])
    series = {"autopilot": {"t_s": t, "ours_rpy_rad": d, "other_rpy_rad": z, "source": "ATTITUDE"},
              "simstate": {"t_s": t, "ours_rpy_rad": d, "other_rpy_rad": z, "autopilot_rpy_rad": z}}
    (png,) = plot_attitude_accuracy(series, tmp_path, "test")
    assert png.name == "attitude_accuracy.png" and png.stat().st_size > 10_000
    assert plot_attitude_accuracy({"autopilot": None, "simstate": None}, tmp_path / "none") == []


@pytest.mark.slow
def test_replay_on_ecf_judges_our_attitude_against_the_autopilots_in_json_and_figure(tmp_path):
    """An autopilot log (SCALED_IMU, ATTITUDE_QUATERNION, GPS_RAW_INT, no SIMSTATE) replayed
    on --estimator ecf: ``attitude_accuracy`` against the autopilot's, none against SIMSTATE,
    printed, and drawn with --plot (attitude_accuracy.png)."""
    from click.testing import CliRunner

    from sitl_ctl.cli import main
    from sitl_ctl.replay.engine import synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 12.0)
    jpath, figs = tmp_path / "r.json", tmp_path / "figs"
    r = CliRunner().invoke(main, ["replay", str(path), "--estimator", "ecf", "--json", str(jpath), "--plot", str(figs)])
    assert r.exit_code == 0, r.output
    acc = json.loads(jpath.read_text())["attitude_accuracy"]
    a = acc["vs_autopilot"]
    assert a["source"] == "ATTITUDE_QUATERNION" and a["n"] > 100 and a["duration_s"] > 4.0
    assert {"roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg", "angle_rms_deg"} <= set(a) and acc["imu"] == "SCALED_IMU"
    # the synthetic tilt is exact and the IMU's noise small: roll and pitch agree closely
    assert a["roll_rms_deg"] < 2.0 and a["pitch_rms_deg"] < 2.0
    assert acc["vs_simstate"] is None and acc["autopilot_vs_simstate"] is None
    assert "attitude, ours vs the autopilot's" in r.output and "SIMSTATE" not in r.output
    assert (figs / "attitude_accuracy.png").stat().st_size > 10_000


@pytest.mark.slow
def test_replay_on_ecf_of_the_recorded_sitl_flight_meets_the_goals_against_simstate():
    """The recorded ArduCopter SITL flight through the live pipeline: our attitude against
    SIMSTATE within the goals (roll, pitch <= 0.5 deg, yaw <= 3 deg RMS), the EKF3's beside."""
    from sitl_ctl.replay.engine import replay_file

    res = replay_file(Path(__file__).parent / "data" / "arducopter_sitl_flight.tlog", overrides={"estimator": "ecf"})
    acc = res["attitude_accuracy"]
    ours, ekf = acc["vs_simstate"], acc["autopilot_vs_simstate"]
    print({k: {m: round(v[m], 3) for m in ("roll_rms_deg", "pitch_rms_deg", "yaw_rms_deg")} for k, v in
           (("ours", ours), ("ekf3", ekf), ("ours vs ekf3", acc["vs_autopilot"]))})
    assert res["config"]["sensor_timing"] == "ardupilot" and ours["n"] > 2000
    assert ours["roll_rms_deg"] <= 0.5 and ours["pitch_rms_deg"] <= 0.5 and ours["yaw_rms_deg"] <= 3.0
    assert ekf["yaw_rms_deg"] < 3.0 and acc["vs_autopilot"]["n"] > 2000


def test_an_ecf_replay_gives_the_same_bits_every_time(tmp_path):
    """The ECF's magnetic-model year comes from the log (its first stamp), never from the
    clock while replaying: two replays of one log are equal column for column."""
    from sitl_ctl.replay.engine import _log_year, replay_file, synthetic_tlog

    path = tmp_path / "ap.tlog"
    synthetic_tlog(path, 3.0)
    runs = [replay_file(path, overrides={"estimator": "ecf"}, rate_hz=20.0, keep_log=True) for _ in range(2)]
    assert runs[0]["config"]["mag_year"] == _log_year(path.read_bytes()) is not None
    a, b = (r["_runlog"].arrays() for r in runs)
    assert len(a["t_s"]) > 20 and set(a) == set(b)
    assert all(np.array_equal(a[k], b[k], equal_nan=True) for k in a if a[k].dtype.kind == "f")


def test_px4_neutral_setpoints_are_not_ticks():
    """PX4's neutral setpoint (attitude and thrust, body rates ignored), streamed before the
    OFFBOARD switch and during the release, is not a tick's command; a rates command is."""
    from sitl_ctl.link.encode import attitude_target_rates
    from sitl_ctl.link.px4 import neutral_setpoint
    from sitl_ctl.runtime.pipeline import is_command

    assert not is_command(neutral_setpoint(1, 1, 0.3, 0.5))
    assert is_command(attitude_target_rates(1, 1, [0.1, 0.0, -0.2], 0.5, 10))
