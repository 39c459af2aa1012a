"""Telemetry logs (.tlog) as a source: fast, robust reading of recorded MAVLink.

A tlog, as MAVProxy and ``sitl-ctl fly`` write it, is a plain sequence of records

    [8-byte big-endian uint64: microseconds since the Unix epoch][one MAVLink v1 or v2 frame]

with nothing between records. ``TlogReader`` walks the file in memory, checks every frame's
CRC (CRC-16/MCRF4XX with the message's CRC_EXTRA, the same check pymavlink makes) and
decodes frames into pymavlink message objects equal to what ``MAVLink.decode`` returns.
The walk and the CRCs run compiled (``_k_scan``, numba; ``_iter_python`` is the readable
reference it is tested against), only the frames asked for are decoded, in Python, by the
frame check and decoder the live link parses with (``sitl_ctl.link.framing``): on the
bench's synthetic log that reads about 6x as many messages per second as pymavlink's own
byte-at-a-time tlog reader (``sitl-ctl bench``, "our tlog reader alone"). The replay has to
stay within half of pymavlink's raw parse rate while also running the estimator and the
controller, so the parser is where the time is won.

Damage is counted, never fatal (``TlogStats``):

* ``bad_crc``      a frame at a record boundary whose CRC does not match;
* ``resyncs`` / ``skipped_bytes``  junk between records (corrupt headers, torn writes): the
  reader searches forward for the next record whose frame has a good CRC and whose stamp is
  within ``RESYNC_WINDOW_S`` of the last good one (pymavlink uses the same 3-day window);
* ``truncated``    the last record runs past the end of the file (a log cut mid-write);
* ``unknown``      a well-formed frame of a message id the dialect does not know (its CRC
  cannot be checked; it is skipped, not decoded);
* ``gaps``         stamps more than ``gap_s`` apart;
* ``out_of_order`` stamps going back by less than ``back_tolerance_s`` (a fly tlog stamps
  each command with its tick's wake time, a little before the messages read in that tick):
  those are delivered exactly as stamped;
* ``late``         a record stamped further back than that: out of order (a shuffled or
  merged file), delivered at the newest stamp so far (no time passing) -- it neither moves
  the clock back nor, once the stream goes on, stretches the log;
* ``clock_jumps``  the clock itself stepped: forward by more than ``clock_jump_s`` (a
  wall-clock step, not a silence), or back, seen as ``CLOCK_STEP_RECORDS`` late records in
  a row that follow each other as a stream does (each within -``back_tolerance_s`` ..
  ``gap_s`` of the one before): the replay clock then follows the new stamps.

``bad_frames`` = bad_crc + resyncs + truncated. Time: ``t_s = t_us / 1e6`` exactly (the
runtime stamps its ticks with that same expression, the determinism rule in
``sitl_ctl.runtime.loop``), except that after a clock jump the stamps are shifted by a whole
number of microseconds so the replay clock never runs back by more than
``back_tolerance_s`` nor leaps hours ahead: a backward jump is replayed as no time passing,
a forward jump as ``gap_s``. The replay clock's span is therefore bounded by the span of
the stamps present, whatever their order.
"""
from __future__ import annotations

import atexit
import os
import struct
import time
import weakref
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Iterable, Iterator

import numpy as np

from sitl_ctl._jit import JIT_ENABLED, jit
from sitl_ctl.link.framing import (HEADER_V1, HEADER_V2, IFLAG_SIGNED, MAGIC_V1, MAGIC_V2, SIGNATURE_LEN,
                                   FrameDecoder, crc_extra_table, default_dialect, k_frame, x25crc)

RESYNC_WINDOW_S = 3 * 24 * 3600.0  # as pymavlink's mavlogfile.scan_timestamp
CLOCK_STEP_RECORDS = 8  # late records in a stream-like row that make a backward clock step
_TS = struct.Struct(">Q")


@dataclass
class TlogStats:
    bytes: int = 0
    frames: int = 0  # good frames (CRC checked), decoded or not
    bad_crc: int = 0
    resyncs: int = 0
    skipped_bytes: int = 0
    truncated: int = 0
    unknown: int = 0
    gaps: int = 0
    max_gap_s: float = 0.0
    clock_jumps: int = 0
    out_of_order: int = 0  # stamps up to back_tolerance_s before the newest one (kept as stamped)
    late: int = 0  # stamps further back, not a clock step: delivered at the newest stamp
    first_t_s: float | None = None
    last_t_s: float | None = None
    by_type: dict[str, int] = field(default_factory=dict)

    @property
    def bad_frames(self) -> int:
        return self.bad_crc + self.resyncs + self.truncated

    @property
    def log_duration_s(self) -> float:
        """Replay-clock span (clock jumps removed)."""
        if self.first_t_s is None or self.last_t_s is None:
            return 0.0
        return self.last_t_s - self.first_t_s

    def to_dict(self) -> dict:
        d = asdict(self)
        d["bad_frames"] = self.bad_frames
        d["log_duration_s"] = self.log_duration_s
        return d


def _skip_to(st, i: int, j: int | None, n: int) -> int | None:
    """Count the bytes skipped from a bad record at i to the next good one at j (or to the
    end of the file, n, when resync found none) and return where reading goes on (None: stop)."""
    if j is None:
        st.skipped_bytes += n - i
        return None
    st.skipped_bytes += j - i
    return j


class FrameHeader:
    """A frame read without its payload: its type and header fields, nothing decoded.

    ``TlogReader(header_only=...)`` yields these for the types a consumer only counts and
    times (a replay's pipeline drops every IMU message but the one it reads): it answers
    what the replay asks of any message (``get_type``, ``get_srcSystem``, ``_header``) and
    costs a tenth of a decoded message.
    """

    __slots__ = ("_type", "msgId", "seq", "srcSystem", "srcComponent")

    def __init__(self, name: str, msgid: int, seq: int, src_system: int, src_component: int) -> None:
        self._type = name
        self.msgId = msgid
        self.seq = seq
        self.srcSystem = src_system
        self.srcComponent = src_component

    @property
    def _header(self) -> "FrameHeader":  # the fields a pymavlink message keeps in its header
        return self

    def get_type(self) -> str:
        return self._type

    def get_msgId(self) -> int:
        return self.msgId

    def get_seq(self) -> int:
        return self.seq

    def get_srcSystem(self) -> int:
        return self.srcSystem

    def get_srcComponent(self) -> int:
        return self.srcComponent

    def __repr__(self) -> str:
        return f"FrameHeader({self._type}, sys={self.srcSystem}, comp={self.srcComponent})"


class HeaderRun:
    """Consecutive header-only frames (``TlogReader(header_runs=True)``), in file order: for
    each, its stamp (s), source system and message id -- what a consumer that only counts
    and times them reads, without an object and a step of the iteration per frame."""

    __slots__ = ("t_s", "src_systems", "msg_ids")

    def __init__(self, t_s: list[float], src_systems: list[int], msg_ids: list[int]) -> None:
        self.t_s = t_s
        self.src_systems = src_systems
        self.msg_ids = msg_ids

    def __len__(self) -> int:
        return len(self.t_s)

    def __repr__(self) -> str:
        return f"HeaderRun({len(self.t_s)} frames)"


def _header_runs(it: Iterator[tuple[float, object]]) -> Iterator[tuple[float, object]]:
    """``FrameHeader``s of a walk gathered into ``HeaderRun``s (the Python walk's way; the
    compiled walk builds them from its arrays)."""
    ts: list[float] = []
    sy: list[int] = []
    ids: list[int] = []
    for t, m in it:
        if type(m) is FrameHeader:
            ts.append(t)
            sy.append(m.srcSystem)
            ids.append(m.msgId)
            continue
        if ts:
            yield ts[-1], HeaderRun(ts, sy, ids)
            ts, sy, ids = [], [], []
        yield t, m
    if ts:
        yield ts[-1], HeaderRun(ts, sy, ids)


class TlogReader:
    """Iterate a tlog as ``(t_s, msg)`` in file (recorded) order; damage goes to ``stats``.

    ``types``: message names to decode (others are CRC-checked, counted and skipped, which
    is what makes a selective replay fast); None decodes every known message.
    ``header_only``: message names yielded as a ``FrameHeader`` (type and header, no
    payload decoded) in their place in the stream, whether or not ``types`` names them;
    with ``header_runs``, each run of consecutive ones as one ``(t_last, HeaderRun)``.
    """

    def __init__(self, path: str | Path | bytes, *, dialect=None, types: Iterable[str] | None = None,
                 gap_s: float = 0.5, clock_jump_s: float = 60.0, back_tolerance_s: float = 0.1,
                 engine: str = "auto", header_only: Iterable[str] = (), header_runs: bool = False) -> None:
        self.header_runs = bool(header_runs)
        if isinstance(path, (bytes, bytearray, memoryview)):
            self.buf = bytes(path)
            self.path = None
        else:
            self.path = Path(path)
            self.buf = self.path.read_bytes()
        self.dialect = dialect or default_dialect()
        self._dec = FrameDecoder(self.dialect)
        if types is None:
            self._want = set(self._dec.crc_extra)
        else:
            by_name = {cls.msgname: mid for mid, cls in self.dialect.mavlink_map.items()}
            unknown = sorted(set(types) - set(by_name))
            if unknown:
                raise ValueError(f"unknown MAVLink message name(s): {', '.join(unknown)}")
            self._want = {by_name[n] for n in types}
        header_only = set(header_only)
        if header_only:
            by_name = {cls.msgname: mid for mid, cls in self.dialect.mavlink_map.items()}
            unknown = sorted(header_only - set(by_name))
            if unknown:
                raise ValueError(f"unknown MAVLink message name(s): {', '.join(unknown)}")
        self._bare = frozenset(by_name[n] for n in header_only) if header_only else frozenset()
        self._want |= self._bare
        self.gap_s = float(gap_s)
        self.clock_jump_s = float(clock_jump_s)
        self.back_tolerance_s = float(back_tolerance_s)
        if engine not in ("auto", "jit", "python"):
            raise ValueError(f"engine must be auto, jit or python, got {engine!r}")
        self.engine = ("jit" if JIT_ENABLED else "python") if engine == "auto" else engine
        self.stats = TlogStats(bytes=len(self.buf))
        self.position = 0  # bytes of the file read so far (for progress reports)
        self._names = {mid: cls.msgname for mid, cls in self.dialect.mavlink_map.items()}

    def _header_of(self, buf, start: int, hdr: int, msgid: int) -> FrameHeader:
        """The ``FrameHeader`` of the frame whose header starts at buf[start]."""
        o = 4 if hdr == HEADER_V2 else 2  # seq, sysid, compid follow
        return FrameHeader(self._names[msgid], msgid, buf[start + o], buf[start + o + 1], buf[start + o + 2])

    # -- frame scanning -------------------------------------------------------------------

    def _frame_at(self, i: int, n: int):
        """Frame geometry of a record at i: (end, hdr, plen, sig, msgid) or a failure code.

        Codes: "short" (runs past EOF), "magic" (no frame start), "crc" (CRC mismatch),
        "unknown" (id not in dialect, CRC uncheckable).
        """
        buf = self.buf
        if i + 8 + HEADER_V1 + 2 > n:
            return "short"
        magic = buf[i + 8]
        s = i + 8
        if magic == MAGIC_V2:
            if s + HEADER_V2 + 2 > n:
                return "short"
            plen = buf[s + 1]
            sig = SIGNATURE_LEN if buf[s + 2] & IFLAG_SIGNED else 0
            hdr = HEADER_V2
            msgid = buf[s + 7] | (buf[s + 8] << 8) | (buf[s + 9] << 16)
        elif magic == MAGIC_V1:
            plen = buf[s + 1]
            sig = 0
            hdr = HEADER_V1
            msgid = buf[s + 5]
        else:
            return "magic"
        end = s + hdr + plen + 2 + sig
        if end > n:
            return "short"
        extra = self._dec.crc_extra.get(msgid)
        if extra is None:
            return ("unknown", end)
        crc = x25crc(buf[s + 1:s + hdr + plen], 0xFFFF)
        crc = x25crc(bytes((extra,)), crc)
        if crc != (buf[end - sig - 2] | (buf[end - sig - 1] << 8)):
            return "crc"
        return (end, hdr, plen, sig, msgid)

    def _resync(self, i: int, n: int, last_t_us: int | None):
        """Next record start j > i whose frame is good (CRC) and whose stamp is plausible."""
        buf = self.buf
        j = i + 1
        while True:
            a = buf.find(b"\xfd", j + 8)
            b = buf.find(b"\xfe", j + 8)
            cands = [x for x in (a, b) if x >= 0]
            if not cands:
                return None
            pos = min(cands)
            j = pos - 8
            r = self._frame_at(j, n)
            if isinstance(r, tuple) and not isinstance(r[0], str):
                t_us = min(_TS.unpack_from(buf, j)[0], _STAMP_MAX)
                if last_t_us is None or abs(t_us - last_t_us) <= RESYNC_WINDOW_S * 1e6:
                    return j
            j += 1

    def __iter__(self) -> Iterator[tuple[float, object]]:
        if self.engine == "jit":
            return self._iter_jit()
        return _header_runs(self._iter_python()) if self.header_runs else self._iter_python()

    def _tables(self):
        extra = crc_extra_table(self._dec.crc_extra)
        want = np.zeros(extra.shape[0], dtype=np.uint8)
        for mid in self._want:
            want[mid] = 1
        return extra, want

    def _iter_jit(self) -> Iterator[tuple[float, object]]:
        """The compiled walk (``_k_scan``); same results as ``_iter_python``, tested."""
        buf = np.frombuffer(self.buf, dtype=np.uint8)
        st_ = self.stats
        extra, want = self._tables()
        counts = np.zeros(extra.shape[0], dtype=np.int64)
        state = np.zeros(_N_STATE, dtype=np.int64)
        prm = np.array([int(round(self.gap_s * 1e6)), int(round(self.clock_jump_s * 1e6)),
                        int(round(self.back_tolerance_s * 1e6)), int(RESYNC_WINDOW_S * 1e6), CLOCK_STEP_RECORDS],
                       dtype=np.int64)
        cap = 4096
        o = [np.zeros(cap, dtype=np.int64) for _ in range(7)]
        dec = self._dec.decode
        header_of, bare = self._header_of, self._bare
        raw_buf = self.buf
        runs = self.header_runs and bool(bare)
        if runs:  # message id -> header only
            bare_tab = np.zeros(extra.shape[0], dtype=bool)
            bare_tab[list(bare)] = True
        try:
            while state[_S_DONE] == 0:
                k = _k_scan(buf, extra, want, counts, state, prm, *o)
                self.position = int(state[_S_I])
                if k and runs:
                    yield from self._with_runs(k, o, bare_tab, buf)
                elif k:
                    starts, ends, hdrs, plens, sigs, ts, ids = (a[:k].tolist() for a in o)
                    for j in range(k):
                        mid = ids[j]
                        yield ts[j] / 1e6, (header_of(raw_buf, starts[j], hdrs[j], mid) if mid in bare else
                                            dec(raw_buf, starts[j], ends[j], hdrs[j], plens[j], sigs[j], mid))
                elif state[_S_DONE] == 0 and state[_S_I] >= len(raw_buf):
                    break
        finally:
            st = state.tolist()
            st_.frames += st[_S_FRAMES]
            st_.gaps += st[_S_GAPS]
            st_.clock_jumps += st[_S_JUMPS]
            st_.out_of_order += st[_S_BACK]
            st_.late += st[_S_LATE]
            st_.max_gap_s = max(st_.max_gap_s, st[_S_MAX_GAP] / 1e6)
            st_.bad_crc += st[_S_BAD_CRC]
            st_.resyncs += st[_S_RESYNCS]
            st_.truncated += st[_S_TRUNC]
            st_.unknown += st[_S_UNKNOWN]
            st_.skipped_bytes += st[_S_SKIPPED]
            if st[_S_HAVE]:
                if st_.first_t_s is None:
                    st_.first_t_s = st[_S_FIRST] / 1e6
                st_.last_t_s = st[_S_LAST_T] / 1e6
            names = self._names
            for mid in np.flatnonzero(counts).tolist():
                st_.by_type[names[mid]] = st_.by_type.get(names[mid], 0) + int(counts[mid])

    def _with_runs(self, k: int, o: list, bare_tab: np.ndarray, buf: np.ndarray):
        """One scan's k frames: the decoded ones, and the header-only ones between them as
        HeaderRuns (stamps, source systems and ids taken from the scan's arrays at once)."""
        starts_a, hdrs_a, ids_a = o[0][:k], o[2][:k], o[6][:k]
        decoded = np.flatnonzero(~bare_tab[ids_a]).tolist()
        # the float ts[j] / 1e6 gives, per frame (stamps < 2**53 us)
        t_s, src = (o[5][:k] / 1e6).tolist(), buf[starts_a + np.where(hdrs_a == HEADER_V2, 5, 3)].tolist()
        starts, ends, hdrs, plens, sigs, ids = (a[:k].tolist() for a in (o[0], o[1], o[2], o[3], o[4], o[6]))
        dec, raw_buf = self._dec.decode, self.buf
        prev = 0
        for j in decoded:
            if j > prev:
                yield t_s[j - 1], HeaderRun(t_s[prev:j], src[prev:j], ids[prev:j])
            yield t_s[j], dec(raw_buf, starts[j], ends[j], hdrs[j], plens[j], sigs[j], ids[j])
            prev = j + 1
        if prev < k:
            yield t_s[k - 1], HeaderRun(t_s[prev:k], src[prev:k], ids[prev:k])

    def _iter_python(self) -> Iterator[tuple[float, object]]:
        """The reference walk, in plain Python (also the path when numba is off)."""
        buf, n, st = self.buf, len(self.buf), self.stats
        want = bytearray(1 << 16)  # msgid -> 1 if decoded (ids >= 65536 take the slow path)
        for mid in self._want:
            if mid < len(want):
                want[mid] = 1
        extra_tab = [-1] * (1 << 16)
        extra_bytes = [b""] * (1 << 16)
        for mid, e in self._dec.crc_extra.items():
            if mid < len(extra_tab) and e >= 0:
                extra_tab[mid] = e
                extra_bytes[mid] = bytes((e,))
        counts: dict[int, int] = {}  # msgid -> frames (a dict: a short log holds a few dozen ids)
        dec = self._dec.decode
        frame_at = self._frame_at
        crcf = x25crc
        unpack_ts = _TS.unpack_from
        gap_us = int(round(self.gap_s * 1e6))
        jump_us = int(round(self.clock_jump_s * 1e6))
        back_us = int(round(self.back_tolerance_s * 1e6))
        offset_us = 0  # added to raw stamps after clock jumps (whole microseconds)
        last_raw: int | None = None
        last_t = 0  # newest replay-clock stamp so far (us)
        run_n = run_raw = 0  # the row of late records so far (a backward clock step at CLOCK_STEP_RECORDS)
        frames = gaps = jumps = back = late = 0
        max_gap_us = 0
        first_t_us: int | None = None
        i = 0
        try:
            while i < n:
                # -- fast path: a whole, unsigned frame of a known id with a good CRC --------
                s = i + 8
                r = None
                if s + 12 <= n:
                    magic = buf[s]
                    if magic == MAGIC_V2 and not (buf[s + 2] & IFLAG_SIGNED) and buf[s + 9] == 0:
                        plen = buf[s + 1]
                        hdr = HEADER_V2
                        msgid = buf[s + 7] | (buf[s + 8] << 8)
                    elif magic == MAGIC_V1:
                        plen = buf[s + 1]
                        hdr = HEADER_V1
                        msgid = buf[s + 5]
                    else:
                        msgid = -1
                    if msgid >= 0 and extra_tab[msgid] >= 0:
                        end = s + hdr + plen + 2
                        if end <= n:
                            crc = crcf(extra_bytes[msgid], crcf(buf[s + 1:end - 2], 0xFFFF))
                            if crc == buf[end - 2] | (buf[end - 1] << 8):
                                r = (end, hdr, plen, 0, msgid)
                if r is None:
                    # -- slow path: signed frames, 24-bit ids, damage ---------------------------
                    r = frame_at(i, n)
                    if type(r) is str:  # "crc", "magic" or "short": one bad frame, then resync
                        j = self._resync(i, n, last_raw)
                        if j is None and r == "short":
                            st.truncated += 1  # the log ends inside this record
                        elif r == "crc":
                            st.bad_crc += 1
                        else:
                            st.resyncs += 1
                        i = _skip_to(st, i, j, n)
                        if i is None:
                            break
                        continue
                    if type(r[0]) is str:
                        # Unknown message id: its CRC cannot be checked, so trust its length
                        # only when a record (or the end of the file) follows; else it is junk.
                        nxt = r[1]
                        if nxt == n or (nxt + 8 < n and buf[nxt + 8] in (MAGIC_V1, MAGIC_V2)):
                            st.unknown += 1
                            i = nxt
                            continue
                        st.resyncs += 1
                        i = _skip_to(st, i, self._resync(i, n, last_raw), n)
                        if i is None:
                            break
                        continue
                end, hdr, plen, sig, msgid = r
                raw = min(unpack_ts(buf, i)[0], _STAMP_MAX)  # as the kernel: no overflow
                # Clock bookkeeping on the replay clock.
                t_us = raw + offset_us
                if last_raw is not None:
                    dt = t_us - last_t
                    if dt < -back_us:
                        # Further back than a tick's wake time: out of order, or the clock
                        # stepped back. A step is a row of such records that follow each
                        # other as a stream does; until then each is late.
                        run_n = run_n + 1 if (run_n and -back_us <= raw - run_raw <= gap_us) else 1
                        run_raw = raw
                        if run_n >= CLOCK_STEP_RECORDS:
                            jumps += 1  # the clock stepped back: replay it as no time passing
                            offset_us = last_t - raw
                            run_n = 0
                        else:
                            late += 1
                        t_us = last_t  # no time passing
                    else:
                        run_n = 0
                        if dt < 0:
                            # A record stamped a little before the previous one (a fly tlog
                            # stamps its commands with the tick's wake time, before the
                            # messages read in that tick): kept as stamped, only counted.
                            back += 1
                            dt = 0
                        elif dt > jump_us:
                            jumps += 1  # stepped forward: replay it as a gap of gap_s
                            offset_us = last_t + gap_us - raw
                            dt = gap_us
                            t_us = raw + offset_us
                        if dt > max_gap_us:
                            max_gap_us = dt
                        if dt > gap_us:
                            gaps += 1
                else:
                    first_t_us = raw
                last_raw = raw
                if t_us > last_t:
                    last_t = t_us
                frames += 1
                self.position = end
                if msgid < 65536:
                    counts[msgid] = counts.get(msgid, 0) + 1
                    wanted = want[msgid]
                else:
                    st.by_type[self._names[msgid]] = st.by_type.get(self._names[msgid], 0) + 1
                    wanted = msgid in self._want
                if wanted:
                    yield t_us / 1e6, (self._header_of(buf, s, hdr, msgid) if msgid in self._bare else
                                       dec(buf, s, end, hdr, plen, sig))
                i = end
        finally:
            st.frames += frames
            st.gaps += gaps
            st.clock_jumps += jumps
            st.out_of_order += back
            st.late += late
            st.max_gap_s = max(st.max_gap_s, max_gap_us / 1e6)
            if first_t_us is not None:
                if st.first_t_s is None:
                    st.first_t_s = first_t_us / 1e6
                st.last_t_s = last_t / 1e6
            names = self._names
            for mid in sorted(counts):
                st.by_type[names[mid]] = st.by_type.get(names[mid], 0) + counts[mid]


# ---------------------------------------------------------------------------------------
# The compiled scanner: the same walk as TlogReader's Python loop, in numba
# ---------------------------------------------------------------------------------------
# State vector of the resumable scan (int64). The kernel fills the output arrays with the
# frames to decode and returns when they are full or the file ends; TlogReader decodes
# those in Python and calls it again. Frames not wanted are only counted.
_S_I, _S_HAVE, _S_LAST_RAW, _S_LAST_T, _S_OFFSET, _S_FRAMES, _S_GAPS, _S_JUMPS, _S_BACK, \
    _S_MAX_GAP, _S_FIRST, _S_BAD_CRC, _S_RESYNCS, _S_TRUNC, _S_UNKNOWN, _S_SKIPPED, _S_DONE, \
    _S_LATE, _S_RUN_N, _S_RUN_RAW = range(20)
_N_STATE = 20
_STAMP_MAX = 1 << 53  # stamps are clamped here: a corrupt one cannot overflow the clock sums


@jit
def _k_stamp(buf, i):
    """The record's big-endian uint64 microseconds, clamped to [0, 2**53]."""
    if buf[i] != 0 or (buf[i + 1] & 0xE0) != 0:
        return np.int64(_STAMP_MAX)
    v = np.int64(0)
    for k in range(1, 8):
        v = (v << 8) | np.int64(buf[i + k])
    return v


@jit
def _k_resync(buf, i, n, extra, have_last, last_raw, window_us):
    """Next record start j > i with a good frame and a plausible stamp, or -1."""
    j = i + 1
    while j + 8 < n:
        m = buf[j + 8]
        if m == 0xFD or m == 0xFE:
            code, _e, _h, _p, _s, _m = k_frame(buf, j + 8, n, extra)
            if code == 0:
                if have_last == 0 or abs(float(_k_stamp(buf, j)) - float(last_raw)) <= window_us:
                    return j
        j += 1
    return -1


@jit
def _k_scan(buf, extra, want, counts, st, prm, o_start, o_end, o_hdr, o_plen, o_sig, o_t, o_id):
    """Walk from st[_S_I]; write wanted frames to o_*; return how many were written."""
    n = buf.shape[0]
    gap_us, jump_us, back_us, window_us, step_run = prm[0], prm[1], prm[2], float(prm[3]), prm[4]
    cap = o_start.shape[0]
    k_out = 0
    i = st[0]
    while i < n and k_out < cap:
        code, end, hdr, plen, sig, msgid = k_frame(buf, i + 8, n, extra)
        if code == 4:
            # unknown id: trust its length only if a record (or EOF) follows
            if end == n or (end + 8 < n and (buf[end + 8] == 0xFD or buf[end + 8] == 0xFE)):
                st[14] += 1
                i = end
                continue
            code = 2
        if code != 0:
            j = _k_resync(buf, i, n, extra, st[1], st[2], window_us)
            if j < 0 and code == 1:
                st[13] += 1
            elif code == 3:
                st[11] += 1
            else:
                st[12] += 1
            if j < 0:
                st[15] += n - i
                i = n
                break
            st[15] += j - i
            i = j
            continue
        raw = _k_stamp(buf, i)
        t_us = raw + st[4]
        if st[1] != 0:
            dt = t_us - st[3]
            if dt < -back_us:  # late, or a backward clock step (see TlogReader._iter_python)
                if st[18] != 0 and -back_us <= raw - st[19] <= gap_us:
                    st[18] += 1
                else:
                    st[18] = 1
                st[19] = raw
                if st[18] >= step_run:
                    st[7] += 1
                    st[4] = st[3] - raw
                    st[18] = 0
                else:
                    st[17] += 1
                t_us = st[3]
            else:
                st[18] = 0
                if dt < 0:
                    st[8] += 1
                    dt = 0
                elif dt > jump_us:
                    st[7] += 1
                    st[4] = st[3] + gap_us - raw
                    dt = gap_us
                    t_us = raw + st[4]
                if dt > st[9]:
                    st[9] = dt
                if dt > gap_us:
                    st[6] += 1
        else:
            st[1] = 1
            st[10] = raw
            st[3] = raw
        st[2] = raw
        if t_us > st[3]:
            st[3] = t_us
        st[5] += 1
        counts[msgid] += 1
        if want[msgid] != 0:
            o_start[k_out] = i + 8
            o_end[k_out] = end
            o_hdr[k_out] = hdr
            o_plen[k_out] = plen
            o_sig[k_out] = sig
            o_t[k_out] = t_us
            o_id[k_out] = msgid
            k_out += 1
        i = end
    st[0] = i
    if i >= n:
        st[16] = 1
    return k_out


def read_tlog(path: str | Path, **kw) -> tuple[list[tuple[float, object]], TlogStats]:
    """All decoded ``(t_s, msg)`` of a tlog and its stats (convenience for tests/tools)."""
    r = TlogReader(path, **kw)
    msgs = list(r)
    return msgs, r.stats


# ---------------------------------------------------------------------------------------
# Writing (tests, the bench's synthetic log)
# ---------------------------------------------------------------------------------------


_LIVE_TLOGS: "weakref.WeakSet[TlogWriter]" = weakref.WeakSet()


def _flush_live_tlogs() -> None:
    for w in list(_LIVE_TLOGS):
        try:
            w.close()
        except Exception:
            pass


atexit.register(_flush_live_tlogs)


class TlogWriter:
    """MAVProxy's .tlog: per record ``>Q`` epoch microseconds + the raw frame bytes.

    One writer for a live link (``write`` with the wall time, buffered: flushed every
    ``flush_interval_s`` or ``flush_bytes``, and at exit) and for made-up logs
    (``write_frame`` / ``write_msg`` with exact microsecond stamps). Flushed records survive
    a SIGKILL; ``close`` also fsyncs."""

    def __init__(self, path: str | Path, flush_interval_s: float = 0.2, flush_bytes: int = 32768):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fd: int | None = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
        self._buf = bytearray()
        self._flush_interval_s = flush_interval_s
        self._flush_bytes = flush_bytes
        self._last_flush = time.monotonic()
        self.records = 0
        _LIVE_TLOGS.add(self)

    def write_frame(self, t_us: int, frame: bytes | bytearray) -> None:
        """One record stamped ``t_us`` (epoch microseconds) exactly."""
        if self._fd is None:
            return
        self._buf += _TS.pack(int(t_us)) + bytes(frame)
        self.records += 1
        if len(self._buf) >= self._flush_bytes or time.monotonic() - self._last_flush >= self._flush_interval_s:
            self.flush()

    def write(self, msgbuf: bytes | bytearray, t_wall_s: float | None = None) -> None:
        """One record stamped with the wall time ``t_wall_s`` (now if None)."""
        self.write_frame(int((time.time() if t_wall_s is None else t_wall_s) * 1.0e6), msgbuf)

    def write_msg(self, t_us: int, msg, mav) -> None:
        """Pack ``msg`` with the ``MAVLink`` instance ``mav`` (its sysid/compid/seq)."""
        self.write_frame(t_us, msg.pack(mav))

    def flush(self) -> None:
        if self._fd is None or not self._buf:
            self._last_flush = time.monotonic()
            return
        data = bytes(self._buf)
        self._buf.clear()
        while data:
            n = os.write(self._fd, data)
            data = data[n:]
        self._last_flush = time.monotonic()

    def close(self) -> None:
        if self._fd is None:
            return
        try:
            self.flush()
            os.fsync(self._fd)
        finally:
            os.close(self._fd)
            self._fd = None
            _LIVE_TLOGS.discard(self)

    @property
    def closed(self) -> bool:
        return self._fd is None

    def __enter__(self) -> "TlogWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def pymavlink_parse_rate(path: str | Path) -> dict:
    """pymavlink's own raw parse of the same file: messages and messages/s (the floor).

    ``mavutil.mavlink_connection(path)`` + ``recv_msg()`` until EOF, nothing else done with
    the messages; BAD_DATA pseudo-messages are counted apart.
    """
    import time

    from pymavlink import mavutil

    t0 = time.perf_counter()
    conn = mavutil.mavlink_connection(str(path), dialect="ardupilotmega")
    n = bad = 0
    try:
        while True:
            m = conn.recv_msg()
            if m is None:
                break
            if m.get_type() == "BAD_DATA":
                bad += 1
            else:
                n += 1
    finally:
        conn.close()
    wall = time.perf_counter() - t0
    return {"messages": n, "bad_data": bad, "wall_s": wall, "msgs_per_s": n / wall if wall > 0 else None}
