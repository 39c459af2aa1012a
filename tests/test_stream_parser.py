"""The live link's stream parser (link/framing.py) against pymavlink's robust parser on the
same bytes: a real ArduCopter tlog read as a stream, seeded fuzz (damaged, truncated, junk,
v1, unknown ids, signed with the right key, another key, replayed), in random read sizes.
Every delivered message must equal pymavlink's attribute for attribute; the damage and the
signing refusals must be counted alike."""
from __future__ import annotations

import importlib.util
from pathlib import Path

import numpy as np
import pytest

from sitl_ctl.link import framing
from sitl_ctl.link.connection import _Codec
from sitl_ctl.link.connection import mavlink as M
from sitl_ctl.link.framing import StreamParser
from sitl_ctl.link.signing import passphrase_to_key, signing_timestamp

SITL_LOG = Path(__file__).parent / "data" / "arducopter_sitl_flight.tlog"
KEY = passphrase_to_key("stream parser")
OTHER = passphrase_to_key("not the key")
UNKNOWN_ID = 0x7F00AB  # no dialect has it

_spec = importlib.util.spec_from_file_location("fuzz_link", Path(__file__).parents[1] / "tools" / "fuzz_link.py")
fuzz_link = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(fuzz_link)
_fix_crc = fuzz_link._fix_crc  # a frame's CRC recomputed after a mutation


class _RefCodec(_Codec):
    """pymavlink's parser with the link's signature check, saying why a signed frame was
    refused (what the link read from pymavlink's BAD_DATA before it had its own parser)."""

    def decode(self, msgbuf):
        self.sig_failure = ""
        try:
            return super().decode(msgbuf)
        except M.MAVError as e:
            if e.message == "Invalid signature":
                raise M.MAVError(f"Invalid signature ({self.sig_failure})") from None
            raise


def _codec(cls, key=None, allow=frozenset()):
    c = cls(None, srcSystem=255, srcComponent=191)
    if key is not None:
        c.signing.secret_key = key
        c.signing.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allow
        c.signing.timestamp = signing_timestamp(1_700_000_000.0)
    return c


def pymavlink_parse(chunks, key=None, allow=frozenset()):
    """(messages, bad count, signing refusals) as pymavlink's robust parse gives them."""
    ref = _codec(_RefCodec, key, allow)
    ref.robust_parsing = True
    msgs, bad, rejected = [], 0, []
    for c in chunks:
        for m in ref.parse_buffer(c) or []:
            if m.get_type() != "BAD_DATA":
                msgs.append(m)
            elif m.reason.startswith("Invalid signature"):
                d = bytes(m.data)
                signed = d[0] == 0xFD and d[2] & 1
                kind = ("replayed" if "replayed" in m.reason else "bad_signature") if signed else "unsigned"
                sysid, compid = (d[5], d[6]) if d[0] == 0xFD else (d[3], d[4])
                mid = d[7] | d[8] << 8 | d[9] << 16 if d[0] == 0xFD else d[5]
                rejected.append((kind, sysid, compid, mid))
            else:
                bad += 1
    return msgs, bad, rejected


def our_parse(chunks, key=None, allow=frozenset()):
    p = StreamParser(codec=_codec(_Codec, key, allow))
    msgs = []
    for c in chunks:
        msgs.extend(p.feed(c))
    return msgs, p.bad, p.rejected


def state(m) -> str:
    """Everything a message object holds (repr: NaN equals NaN), its header's too, and the
    order its attributes were set in (what ``vars`` and pymavlink's ``to_dict`` walk)."""
    d = {k: (vars(v) if k == "_header" else v) for k, v in vars(m).items()}
    return f"{type(m).__name__} {list(d)!r} {list(vars(m._header))!r} {sorted(d.items())!r}"


def assert_same(chunks, **kw):
    ref, ours = pymavlink_parse(chunks, **kw), our_parse(chunks, **kw)
    assert [state(m) for m in ours[0]] == [state(m) for m in ref[0]]
    assert ours[1:] == ref[1:]
    return ours


def random_chunks(data: bytes, rng, max_len: int) -> list[bytes]:
    out, i = [], 0
    while i < len(data):
        n = int(rng.integers(1, max_len + 1))
        out.append(data[i:i + n])
        i += n
    return out


# --- a real autopilot's bytes ------------------------------------------------------------------


def test_a_real_tlog_as_a_stream_in_random_reads_equals_pymavlink():
    """The ArduCopter SITL tlog's first 160 KiB fed as a byte stream: the records' 8-byte
    stamps are junk between frames (some hold a magic byte and swallow a frame), which both
    parsers must skip alike; then the frames alone, every one delivered."""
    data = SITL_LOG.read_bytes()[:160 * 1024]
    rng = np.random.default_rng(12)
    msgs, bad, rejected = assert_same(random_chunks(data, rng, 700))
    assert len(msgs) > 2000 and bad > 2000 and rejected == []
    assert {m.get_type() for m in msgs} >= {"HEARTBEAT", "ATTITUDE", "GLOBAL_POSITION_INT", "SCALED_IMU2"}
    frames = b"".join(bytes(m.get_msgbuf()) for m in msgs)
    again, bad, _ = assert_same(random_chunks(frames, rng, 300))
    assert len(again) == len(msgs) and bad == 0


# --- fuzz ----------------------------------------------------------------------------------


def _corpus():
    """Frames of every kind the link meets: v2 unsigned, v1, v2 signed (right key, other key),
    an id no dialect has, RADIO_STATUS (taken unsigned by the allow list)."""
    plain = M.MAVLink(None, srcSystem=1, srcComponent=1)
    v1 = M.MAVLink(None, srcSystem=1, srcComponent=1)
    signed = M.MAVLink(None, srcSystem=1, srcComponent=1)
    signed.signing.secret_key, signed.signing.sign_outgoing, signed.signing.link_id = KEY, True, 3
    signed.signing.timestamp = signing_timestamp(1_700_000_001.0)
    wrong = M.MAVLink(None, srcSystem=1, srcComponent=1)
    wrong.signing.secret_key, wrong.signing.sign_outgoing = OTHER, True
    wrong.signing.timestamp = signing_timestamp(1_700_086_400.0)
    msgs = [M.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3),
            M.MAVLink_attitude_message(1000, 0.1, -0.2, 1.5, 0.0, 0.0, 0.0),
            M.MAVLink_scaled_imu2_message(5, 1, 2, -1000, 3, 4, 5, 6, 7, 8, 0),
            M.MAVLink_statustext_message(6, b"PreArm: fuzz", 0, 0),
            M.MAVLink_attitude_quaternion_message(7, 1.0, 0.0, 0.0, 0.0, 0.01, 0.02, 0.03, [0.0] * 4),
            M.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0),
            M.MAVLink_param_value_message(b"ANGLE_MAX", 3000.0, 9, 500, 3)]
    out = []
    for k in range(3):  # several signed frames of each: rising timestamps
        for m in msgs:
            out.append(bytes(m.pack(plain)))
            out.append(bytes(m.pack(signed)))
            out.append(bytes(m.pack(wrong)))
            if m.id < 256:
                out.append(bytes(m.pack(v1, force_mavlink1=True)))
    unknown = bytearray((0xFD, 4, 0, 0, 9, 1, 1, UNKNOWN_ID & 0xFF, (UNKNOWN_ID >> 8) & 0xFF, UNKNOWN_ID >> 16,
                         1, 2, 3, 4, 0, 0))
    out.append(bytes(unknown))
    return out


def fuzzed_stream(seed: int, frames: int) -> bytes:
    rng = np.random.default_rng(seed)
    corpus = _corpus()
    out = bytearray()
    for _ in range(frames):
        f = bytearray(corpus[int(rng.integers(len(corpus)))])
        r = rng.random()
        if r < 0.45:
            pass  # whole and good (a replayed signed frame when it came before)
        elif r < 0.6:
            for _ in range(int(rng.integers(1, 4))):  # damage, CRC left as it was
                f[int(rng.integers(len(f)))] = int(rng.integers(256))
        elif r < 0.7:
            f[int(rng.integers(10, len(f)))] ^= 1 << int(rng.integers(8))  # payload/signature bit, CRC fixed
            f = _fix_crc(f)
        elif r < 0.78:
            f = f[:int(rng.integers(1, len(f)))]  # torn frame
        elif r < 0.86:
            out += rng.bytes(int(rng.integers(1, 40)))  # junk before it, magic bytes included by chance
            if rng.random() < 0.3:
                out.append(int(rng.choice([0xFD, 0xFE])))
        elif r < 0.92 and f[0] == 0xFD:
            f[2] |= 1 << int(rng.integers(1, 8))  # incompat flags no one knows
            f = _fix_crc(f)
        else:
            f[1] = int(rng.integers(256))  # a lying length byte
        out += f
    return bytes(out)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_fuzzed_bytes_in_random_reads_equal_pymavlink_unsigned_and_signing(seed):
    data = fuzzed_stream(seed, 1500)
    rng = np.random.default_rng(seed + 100)
    chunks = random_chunks(data, rng, 400)
    plain = assert_same(chunks)
    assert plain[1] > 100 and any(m.get_type() == f"UNKNOWN_{UNKNOWN_ID}" for m in plain[0])
    signing = assert_same(chunks, key=KEY, allow=frozenset((M.MAVLINK_MSG_ID_RADIO_STATUS,)))
    kinds = {k for k, *_ in signing[2]}
    assert kinds == {"unsigned", "bad_signature", "replayed"}, kinds
    assert any(m.get_signed() for m in signing[0]) and any(
        m.get_type() == "RADIO_STATUS" and not m.get_signed() for m in signing[0])


def test_the_read_size_changes_nothing_but_where_junk_runs_are_cut():
    data = fuzzed_stream(4, 600)
    whole, bad_whole, _ = our_parse([data])
    byte_by_byte, bad_bytes, _ = our_parse([data[i:i + 1] for i in range(len(data))])
    assert [state(m) for m in byte_by_byte] == [state(m) for m in whole]
    assert bad_bytes >= bad_whole  # a junk run read in pieces is counted once a piece, as pymavlink does


def test_the_kernel_s_python_source_equals_the_compiled_one(monkeypatch):
    data = fuzzed_stream(5, 300)
    chunks = random_chunks(data, np.random.default_rng(5), 200)
    compiled = our_parse(chunks)
    monkeypatch.setattr(framing, "k_stream", getattr(framing.k_stream, "py_func", framing.k_stream))
    python = our_parse(chunks)
    assert [state(m) for m in python[0]] == [state(m) for m in compiled[0]] and python[1:] == compiled[1:]


# --- the rules, one at a time ------------------------------------------------------------------


def _frame(m, mav=None) -> bytes:
    return bytes(m.pack(mav or M.MAVLink(None, srcSystem=1, srcComponent=1)))


def test_a_partial_frame_waits_for_the_rest():
    f = _frame(M.MAVLink_attitude_message(1000, 0.1, -0.2, 1.5, 0.0, 0.0, 0.0))
    p = StreamParser()
    assert p.feed(f[:5]) == [] and p.pending == 5
    assert p.feed(f[5:-1]) == [] and p.pending == len(f) - 1
    (m,) = p.feed(f[-1:])
    assert m.get_type() == "ATTITUDE" and m.roll == pytest.approx(0.1) and p.pending == 0 and p.bad == 0


def test_junk_is_skipped_and_counted_once_a_run_and_a_bad_crc_once_a_frame():
    good = _frame(M.MAVLink_heartbeat_message(2, 3, 81, 4, 4, 3))
    bad = bytearray(good)
    bad[-1] ^= 0xFF
    p = StreamParser()
    got = p.feed(b"\x00\x11junk" + good + bytes(bad) + b"\x01\x02" + good)
    assert [m.get_type() for m in got] == ["HEARTBEAT", "HEARTBEAT"] and p.bad == 3


def test_v1_frames_and_unknown_ids_are_delivered_as_pymavlink_does():
    v1 = bytes(M.MAVLink_attitude_message(5, 0.3, 0.0, 0.0, 0.0, 0.0, 0.0).pack(
        M.MAVLink(None, srcSystem=7, srcComponent=9), force_mavlink1=True))
    unknown = bytes((0xFD, 2, 0, 0, 0, 1, 1, 0xAB, 0x00, 0x7F, 5, 6, 0x12, 0x34))
    p = StreamParser()
    a, u = p.feed(v1 + unknown)
    assert v1[0] == 0xFE and a.get_type() == "ATTITUDE" and (a.get_srcSystem(), a.get_srcComponent()) == (7, 9)
    assert u.get_type() == f"UNKNOWN_{UNKNOWN_ID}" and bytes(u.get_msgbuf()) == unknown and p.bad == 0


def test_signed_frames_without_a_key_are_taken_and_with_one_judged():
    snd = M.MAVLink(None, srcSystem=1, srcComponent=1)
    snd.signing.secret_key, snd.signing.sign_outgoing, snd.signing.link_id = KEY, True, 2
    snd.signing.timestamp = signing_timestamp(1_700_000_001.0)
    f = _frame(M.MAVLink_attitude_message(1, 0.2, 0.0, 0.0, 0.0, 0.0, 0.0), snd)
    (m,) = StreamParser().feed(f)
    assert not m.get_signed()  # no key: pymavlink takes it without checking
    p = StreamParser(codec=_codec(_Codec, KEY))
    (m,) = p.feed(f)
    assert m.get_signed() and m._link_id == 2
    assert p.feed(f) == [] and p.rejected == [("replayed", 1, 1, M.MAVLINK_MSG_ID_ATTITUDE)]
    assert StreamParser(codec=_codec(_Codec, OTHER)).feed(f) == []


def test_every_message_of_the_dialect_decodes_as_pymavlink_decodes_it():
    """Each message id with a seeded random payload, whole and with its tail trimmed (as
    MAVLink 2 trims zeros), from a v2 frame with a good CRC."""
    rng = np.random.default_rng(21)
    stream = bytearray()
    for mid, cls in sorted(M.mavlink_map.items()):
        size = cls.unpacker.size
        for plen in (size, max(1, size // 2)):
            f = bytearray((0xFD, plen, 0, 0, int(rng.integers(256)), 1, 1, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16))
            f += rng.bytes(plen) + b"\x00\x00"
            stream += _fix_crc(f)
    msgs, bad, _ = assert_same([bytes(stream)])
    assert len(msgs) == 2 * len(M.mavlink_map) and bad == 0
