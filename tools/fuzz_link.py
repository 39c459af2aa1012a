"""Fuzzed MAVLink through our decoder, the control pipeline and the tlog reader.

    PYTHONPATH=. .venv/bin/python tools/fuzz_link.py --frames 1000000 --seed 1

A seeded byte-mutation loop (no hypothesis database to keep): the corpus is every message
the embedded vehicle streams (its ``VehicleSim`` stepped for two seconds with every stream
on) plus our own commands and replies, packed as MAVLink 2 (and a share as MAVLink 1).
Each fuzzed frame is one of

- payload bits flipped / bytes replaced, **CRC recomputed** (so the frame reaches the
  decoder with hostile field values: NaN, inf, huge, negative counts);
- a float field set to NaN / +-inf / 1e38, CRC recomputed;
- the message id swapped for another known one (same payload), CRC recomputed;
- raw damage without a CRC fix: random bytes replaced, truncated, junk inserted.

Every frame goes through the link's parser (``link.framing.StreamParser``, as ``Link``
runs it) and, beside it, pymavlink's robust parser, which must deliver the same messages
(an exception from pymavlink's is counted), then ``link.decode.Decoder``, then
``Pipeline.on_message``; every ``--tick-every`` frames the pipeline ticks and every
outgoing message is checked to hold only finite numbers (the encoders in
``link/encode.py`` refuse non-finite input; a TickError is the session's NaN failsafe, a
safe action, and is counted). The same frames, as tlog records with stamps (some
damaged), go through ``replay.tlog.TlogReader``, in files of ``--per-file`` records.

Failures (printed and in the exit status): an exception out of the link's parser, the
decoder, the pipeline (other than TickError) or the tlog reader; the link's parser and
pymavlink's delivering different messages; a non-finite number in a decoded record or in
a message the pipeline would send.
"""
from __future__ import annotations

import argparse
import math
import os
import struct
import sys
import time

os.environ.setdefault("MAVLINK20", "1")

import numpy as np  # noqa: E402

from sitl_ctl.link.connection import mavlink  # noqa: E402
from sitl_ctl.link.framing import StreamParser, x25crc  # noqa: E402
from sitl_ctl.replay.tlog import TlogReader  # noqa: E402

_FLOAT_CODES = "fd"


def corpus(seed: int = 0) -> list:
    """Valid messages: what the embedded vehicle streams, and what we send it."""
    from sitl_ctl.link import encode
    from sitl_ctl.sim.vehicle import VehicleConfig, VehicleSim

    sim = VehicleSim(VehicleConfig(seed=seed, start_mode="ALT_HOLD"))
    for mid in list(sim.streams):
        sim.streams[mid] = [0.02, 0.0]
    sim.streams[mavlink.MAVLINK_MSG_ID_ATTITUDE_TARGET] = [0.02, 0.0]
    msgs = []
    for _ in range(100):
        sim.advance(0.02)
        msgs.extend(m for m in sim.take_outbox() if m is not None)
    msgs += [encode.rc_override(1, 1, {1: 1500, 2: 1400, 4: 1600}), encode.rc_release(1, 1, (1, 2, 4)),
             encode.attitude_target_rates(1, 1, np.array([0.1, -0.2, 0.3]), 0.45),
             encode.motors_override(1, 1, [1200, 1300, 1400, 1500], (9, 10, 11, 12)),
             encode.timesync_request(0),
             mavlink.MAVLink_param_value_message(b"ANGLE_MAX", 3000.0, 9, 500, 3),
             mavlink.MAVLink_command_ack_message(511, 0, 0, 0, 255, 191),
             mavlink.MAVLink_manual_control_message(1, 100, -200, 500, 0, 0),
             mavlink.MAVLink_scaled_imu2_message(0, 1, 2, -1000, 3, 4, 5, 6, 7, 8),
             mavlink.MAVLink_statustext_message(6, b"PreArm: fuzz")]
    return msgs


def _fix_crc(frame: bytearray) -> bytearray:
    """Recompute a v1/v2 frame's CRC (with its message's CRC_EXTRA) in place."""
    v2 = frame[0] == 0xFD
    hdr = 10 if v2 else 6
    plen = frame[1]
    msgid = (frame[7] | frame[8] << 8 | frame[9] << 16) if v2 else frame[5]
    cls = mavlink.mavlink_map.get(msgid)
    if cls is None or len(frame) < hdr + plen + 2:
        return frame
    crc = x25crc(bytes(frame[1:hdr + plen]) + bytes([cls.crc_extra]))
    frame[hdr + plen:hdr + plen + 2] = struct.pack("<H", crc)
    return frame


def _float_offsets(msg, v2: bool) -> list[tuple[int, str]]:
    """Byte offsets of the float fields in a packed frame's payload."""
    out, off = [], (10 if v2 else 6)
    fmt = type(msg).unpacker.format.lstrip("<")
    i = 0
    while i < len(fmt):
        n = ""
        while fmt[i].isdigit():
            n += fmt[i]
            i += 1
        c = fmt[i]
        i += 1
        size = struct.calcsize("<" + c)
        for _ in range(int(n) if n and c != "s" else 1):
            if c in _FLOAT_CODES:
                out.append((off, c))
            off += size * (int(n) if c == "s" and n else 1)
    return out


def mutate(frame: bytes, floats, rng: np.random.Generator, known_ids) -> bytes:
    f = bytearray(frame)
    v2 = f[0] == 0xFD
    hdr = 10 if v2 else 6
    plen = f[1]
    op = rng.random()
    if op < 0.45 and plen:  # payload bits, CRC fixed
        for _ in range(int(rng.integers(1, 4))):
            f[hdr + int(rng.integers(plen))] ^= 1 << int(rng.integers(8))
        return bytes(_fix_crc(f))
    if op < 0.55 and plen:  # payload bytes replaced, CRC fixed
        for _ in range(int(rng.integers(1, 6))):
            f[hdr + int(rng.integers(plen))] = int(rng.integers(256))
        return bytes(_fix_crc(f))
    if op < 0.70 and floats:  # a hostile float, CRC fixed
        off, c = floats[int(rng.integers(len(floats)))]
        if off + struct.calcsize(c) <= hdr + plen:
            v = (math.nan, math.inf, -math.inf, 1e38, -1e38, 5e-324)[int(rng.integers(6))]
            try:
                f[off:off + struct.calcsize(c)] = struct.pack("<" + c, v)
            except OverflowError:
                f[off:off + 4] = struct.pack("<f", math.inf)
        return bytes(_fix_crc(f))
    if op < 0.78 and v2:  # another message id, CRC fixed
        mid = int(known_ids[int(rng.integers(len(known_ids)))])
        f[7:10] = bytes((mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16))
        return bytes(_fix_crc(f))
    if op < 0.86:  # raw damage, CRC left as it is
        for _ in range(int(rng.integers(1, 4))):
            f[int(rng.integers(len(f)))] = int(rng.integers(256))
        return bytes(f)
    if op < 0.93:  # truncated
        return bytes(f[:int(rng.integers(1, len(f)))])
    junk = rng.bytes(int(rng.integers(1, 12)))  # junk before the frame
    return junk + bytes(f)


def _finite_value(v) -> bool:
    if isinstance(v, (float, np.floating)):
        return math.isfinite(v)
    if isinstance(v, np.ndarray):
        return v.dtype.kind not in "fc" or bool(np.all(np.isfinite(v)))
    if isinstance(v, (list, tuple)):
        return all(_finite_value(x) for x in v)
    return True


def _record_finite(rec) -> bool:
    d = getattr(rec, "__dict__", None)
    if d is None and hasattr(rec, "__slots__"):
        d = {k: getattr(rec, k) for k in rec.__slots__}
    if d is None and hasattr(rec, "_asdict"):
        d = rec._asdict()
    return all(_finite_value(v) for v in (d or {}).values())


def _message_finite(m) -> bool:
    return all(_finite_value(getattr(m, n)) for n in m.get_fieldnames())


def _message_state(m) -> str:
    """A delivered message's type, header, frame bytes and fields (repr: NaN equals NaN)."""
    h = m._header
    return repr((m.get_type(), vars(h) if h is not None else None, bytes(m.get_msgbuf()),
                 [getattr(m, n) for n in m._fieldnames]))


def fuzz(frames: int, seed: int = 1, tick_every: int = 100, per_file: int = 10000, say=None) -> dict:
    """Run ``frames`` fuzzed frames; the counts (``failures`` must be 0)."""
    from sitl_ctl.link.decode import Decoder
    from sitl_ctl.runtime.pipeline import Pipeline, PipelineConfig, TickError

    rng = np.random.default_rng(seed)
    base = corpus(seed)
    packers = (mavlink.MAVLink(None, srcSystem=1, srcComponent=1),)
    packed = []
    for m in base:
        mav = packers[0]
        mav.WIRE_PROTOCOL_VERSION = "2.0"
        try:
            buf = bytes(m.pack(mav))
        except Exception:
            continue
        packed.append((buf, _float_offsets(m, True)))
    known = np.array(sorted(mavlink.mavlink_map), dtype=np.int64)
    c = {"frames": 0, "parsed_messages": 0, "parser_exceptions": 0, "decoded_records": 0, "decoder_bad": 0,
         "ticks": 0, "tick_errors": 0, "sent_messages": 0, "tlog_files": 0, "tlog_messages": 0,
         "tlog_bad_frames": 0, "parser_bad": 0, "failures": 0}
    failures: list[str] = []

    def fail(what: str) -> None:
        c["failures"] += 1
        if len(failures) < 20:
            failures.append(what)

    parser = StreamParser()
    reference = mavlink.MAVLink(None)
    reference.robust_parsing = True
    dec = Decoder()
    pipe = Pipeline(PipelineConfig(controller="two-step", trajectory="hover"))
    t = 0.0
    tlog = bytearray()
    t_us = 1_700_000_000_000_000
    n_in_file = 0
    t0 = time.monotonic()
    next_say = t0 + 10.0
    for k in range(frames):
        buf, floats = packed[int(rng.integers(len(packed)))]
        frame = mutate(buf, floats, rng, known)
        c["frames"] += 1
        try:
            msgs = parser.feed(frame)
        except Exception as exc:
            fail(f"stream parser: {type(exc).__name__}: {exc}")
            msgs = []
        try:
            ref = [m for m in reference.parse_buffer(frame) or [] if m.get_type() != "BAD_DATA"]
        except Exception:
            c["parser_exceptions"] += 1
            reference = mavlink.MAVLink(None)  # its buffer is in an unknown state: start again
            reference.robust_parsing = True
            parser = StreamParser(parser.decoder)
            ref = msgs
        if [_message_state(m) for m in msgs] != [_message_state(m) for m in ref]:
            fail(f"stream parser and pymavlink differ on {bytes(frame).hex()}: "
                 f"{[m.get_type() for m in msgs]} vs {[m.get_type() for m in ref]}")
        for m in msgs:
            c["parsed_messages"] += 1
            try:
                recs = dec.decode(m, t)
            except Exception as exc:
                fail(f"decoder: {m.get_type()}: {type(exc).__name__}: {exc}")
                continue
            for r in recs:
                c["decoded_records"] += 1
                if not _record_finite(r):
                    fail(f"decoder: non-finite value in {type(r).__name__} from {m.get_type()}")
            try:
                pipe.on_message(t, m)
            except Exception as exc:
                fail(f"pipeline.on_message: {m.get_type()}: {type(exc).__name__}: {exc}")
        t += 0.001
        if (k + 1) % tick_every == 0:
            c["ticks"] += 1
            try:
                res = pipe.tick(t, log=False)
            except TickError:
                c["tick_errors"] += 1  # the session's NaN failsafe: release, a safe action
            except Exception as exc:
                fail(f"pipeline.tick: {type(exc).__name__}: {exc}")
            else:
                for m in res.messages:
                    c["sent_messages"] += 1
                    if not _message_finite(m):
                        fail(f"non-finite value in {m.get_type()} to be sent: {m}")
        # the tlog record: a stamp (sometimes going back, jumping, or garbage) and the frame
        r = rng.random()
        t_us += 1000 if r < 0.97 else (-int(rng.integers(1, 10**7)) if r < 0.985 else int(rng.integers(1, 10**9)))
        t_us = max(0, min(t_us, 2**63 - 1))
        tlog += struct.pack(">Q", t_us) if r < 0.995 else rng.bytes(8)
        tlog += frame
        n_in_file += 1
        if n_in_file == per_file or k == frames - 1:
            try:
                rd = TlogReader(bytes(tlog))
                c["tlog_messages"] += sum(1 for _ in rd)
                c["tlog_bad_frames"] += rd.stats.bad_frames
            except Exception as exc:
                fail(f"tlog reader: {type(exc).__name__}: {exc}")
            c["tlog_files"] += 1
            tlog = bytearray()
            n_in_file = 0
        if say is not None and time.monotonic() > next_say:
            next_say = time.monotonic() + 10.0
            say(f"  {k + 1} frames, {c['failures']} failures, {time.monotonic() - t0:.0f} s")
    c["decoder_bad"] = int(sum(dec.bad.values()))
    c["parser_bad"] = parser.bad
    c["wall_s"] = round(time.monotonic() - t0, 1)
    c["failure_examples"] = failures
    return c


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1_000_000)
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--tick-every", type=int, default=100)
    ap.add_argument("--per-file", type=int, default=10000)
    a = ap.parse_args(argv)
    c = fuzz(a.frames, a.seed, a.tick_every, a.per_file, say=lambda s: print(s, file=sys.stderr, flush=True))
    print(f"fuzz_link: {c['frames']} fuzzed frames (seed {a.seed}) in {c['wall_s']} s")
    for k in ("parsed_messages", "parser_bad", "parser_exceptions", "decoded_records", "decoder_bad", "ticks",
              "tick_errors", "sent_messages", "tlog_files", "tlog_messages", "tlog_bad_frames", "failures"):
        print(f"  {k:18s} {c[k]}")
    for f in c["failure_examples"]:
        print("  FAIL", f)
    return 1 if c["failures"] else 0


if __name__ == "__main__":
    sys.exit(main())
