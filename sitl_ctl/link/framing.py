"""MAVLink framing: one CRC-checked frame scanner and one frame decoder, for the live link
(``StreamParser``) and the tlog reader (``sitl_ctl.replay.tlog``).

A frame is

    v1: 0xFE len seq sysid compid msgid          payload[len] crc[2]
    v2: 0xFD len incompat compat seq sysid compid msgid[3] payload[len] crc[2] [signature[13]]

with the CRC-16/MCRF4XX ("x25") of everything after the magic byte up to the payload's end,
continued over the message's CRC_EXTRA byte; the 13-byte signature follows when incompat
bit 0 is set. ``k_frame`` (numba) checks one frame's geometry and CRC; ``FrameDecoder``
turns a good frame's bytes into the pymavlink message object ``MAVLink.decode`` builds,
field for field (the rest of the project reads messages as pymavlink shapes them).

``StreamParser`` is pymavlink's robust parser (``MAVLink.parse_buffer`` with
``robust_parsing``) re-done over the compiled scanner: the same frames delivered from the
same bytes, the same ones refused, at a fraction of the cost of pymavlink's byte-at-a-time
Python. Its rules, pymavlink's:

* bytes before a magic byte are junk: one run of them is one bad count;
* at a magic byte, the length byte (and the signed flag) give the frame's length; a frame
  not yet whole waits for the next ``feed`` (the partial frame is kept);
* a whole frame is consumed whole, whatever is wrong with it (no search for a magic byte
  inside it): v2 incompat flags other than "signed" and a bad CRC are one bad count each;
* a message id the dialect does not know is delivered as ``MAVLink_unknown`` (its CRC
  cannot be checked), before any signature rule, as pymavlink does;
* with a signing key on the codec (``codec.signing.secret_key``), a known frame is kept
  only if ``codec.check_signature`` accepts its signature or, failing that,
  ``codec.signing.allow_unsigned_callback`` accepts its id; the others are listed in
  ``rejected`` as ``(kind, system id, component id, message id)``, kind "unsigned",
  "bad_signature" or "replayed" (the link counts and reports them).
"""
from __future__ import annotations

import operator

import struct

import numpy as np

from sitl_ctl._jit import jit

try:  # pymavlink's own fast CRC (a C extension), and the pure-Python fallback
    from fastcrc.crc16 import mcrf4xx as _mcrf4xx
except Exception:  # pragma: no cover - exercised only where fastcrc is missing
    _mcrf4xx = None

__all__ = ["MAGIC_V1", "MAGIC_V2", "HEADER_V1", "HEADER_V2", "SIGNATURE_LEN", "IFLAG_SIGNED", "x25crc",
           "default_dialect", "crc_extra_table", "k_crc", "k_frame", "FrameDecoder", "FramePacker", "StreamParser"]

MAGIC_V1 = 0xFE
MAGIC_V2 = 0xFD
HEADER_V1 = 6  # magic, len, seq, sysid, compid, msgid
HEADER_V2 = 10  # magic, len, incompat, compat, seq, sysid, compid, msgid (3 bytes)
SIGNATURE_LEN = 13
IFLAG_SIGNED = 0x01


def _x25_py(data: bytes, crc: int = 0xFFFF) -> int:
    for b in data:
        tmp = b ^ (crc & 0xFF)
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = (crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)
    return crc & 0xFFFF


x25crc = _mcrf4xx if _mcrf4xx is not None else _x25_py


def default_dialect():
    """The MAVLink v2 ``ardupilotmega`` dialect (a superset of ``common``; decodes v1 too)."""
    from pymavlink.dialects.v20 import ardupilotmega

    return ardupilotmega


def crc_extra_table(crc_extra: dict[int, int]) -> np.ndarray:
    """Message id -> CRC_EXTRA as an int16 array (-1: an id the dialect does not know)."""
    size = max(1 << 16, max(crc_extra, default=0) + 1)
    extra = np.full(size, -1, dtype=np.int16)
    for mid, e in crc_extra.items():
        extra[mid] = e
    return extra


# ---------------------------------------------------------------------------------------
# The compiled frame check
# ---------------------------------------------------------------------------------------


@jit
def k_crc(buf, a, b, crc):
    """CRC-16/MCRF4XX of buf[a:b] continued from ``crc`` (MAVLink's x25)."""
    for k in range(a, b):
        tmp = (np.int64(buf[k]) ^ (crc & 0xFF)) & 0xFF
        tmp = (tmp ^ (tmp << 4)) & 0xFF
        crc = ((crc >> 8) ^ (tmp << 8) ^ (tmp << 3) ^ (tmp >> 4)) & 0xFFFF
    return crc


FRAME_GOOD, FRAME_SHORT, FRAME_NO_MAGIC, FRAME_BAD_CRC, FRAME_UNKNOWN = range(5)


@jit
def k_frame(buf, s, n, extra):
    """(code, end, hdr, plen, sig, msgid) of the frame starting at s in buf[:n].

    code: 0 good, 1 short (runs past n), 2 no magic byte at s, 3 bad CRC, 4 unknown id
    (CRC uncheckable); ``end`` (one past the frame) is set for 0, 3 and 4.

    The tlog reader's kernels (replay/tlog.py) compile this in (their cache folder is keyed
    by the whole package source, ``_jit.source_cache_dir``, so an edit here recompiles them)."""
    if s + 8 > n:  # shorter than the shortest frame (v1, empty payload)
        return 1, 0, 0, 0, 0, 0
    magic = buf[s]
    if magic == 0xFD:
        if s + 10 + 2 > n:
            return 1, 0, 0, 0, 0, 0
        plen = np.int64(buf[s + 1])
        sig = 13 if (buf[s + 2] & 1) else 0
        hdr = 10
        msgid = np.int64(buf[s + 7]) | (np.int64(buf[s + 8]) << 8) | (np.int64(buf[s + 9]) << 16)
    elif magic == 0xFE:
        plen = np.int64(buf[s + 1])
        sig = 0
        hdr = 6
        msgid = np.int64(buf[s + 5])
    else:
        return 2, 0, 0, 0, 0, 0
    end = s + hdr + plen + 2 + sig
    if end > n:
        return 1, 0, 0, 0, 0, 0
    if msgid >= extra.shape[0] or extra[msgid] < 0:
        return 4, end, hdr, plen, sig, msgid
    crc = k_crc(buf, s + 1, s + hdr + plen, np.int64(0xFFFF))
    crc = k_crc(extra, msgid, msgid + 1, crc)  # extra[msgid] as one more byte
    if crc != (np.int64(buf[end - sig - 2]) | (np.int64(buf[end - sig - 1]) << 8)):
        return 3, end, hdr, plen, sig, msgid
    return 0, end, hdr, plen, sig, msgid


# What the stream scan reports, one row of ``out`` each: (kind, start, end, hdr, plen, sig, msgid)
EV_FRAME, EV_JUNK, EV_BAD_CRC, EV_BAD_FLAGS, EV_UNKNOWN = range(5)


@jit
def k_stream(buf, i, extra, out):
    """pymavlink's robust parse of buf from i: one row of ``out`` per frame or junk run.

    Returns (rows written, where the scan stopped): at the end of buf, at a frame that is
    not whole yet (kept for the next read), or when ``out`` is full."""
    n = buf.shape[0]
    cap = out.shape[0]
    k = 0
    while i < n and k < cap:
        m = buf[i]
        if m != 0xFD and m != 0xFE:
            j = i + 1
            while j < n and buf[j] != 0xFD and buf[j] != 0xFE:
                j += 1
            out[k, 0] = 1  # EV_JUNK
            out[k, 1] = i
            out[k, 2] = j
            k += 1
            i = j
            continue
        code, end, hdr, plen, sig, msgid = k_frame(buf, i, n, extra)
        if code == 1:
            break  # not whole yet
        if m == 0xFD and (buf[i + 2] & 0xFE) != 0:
            ev = 3  # EV_BAD_FLAGS: pymavlink refuses incompat flags it does not know
        elif code == 4:
            ev = 4  # EV_UNKNOWN
        elif code == 3:
            ev = 2  # EV_BAD_CRC
        else:
            ev = 0  # EV_FRAME
        out[k, 0] = ev
        out[k, 1] = i
        out[k, 2] = end
        out[k, 3] = hdr
        out[k, 4] = plen
        out[k, 5] = sig
        out[k, 6] = msgid
        k += 1
        i = end
    return k, i


# ---------------------------------------------------------------------------------------
# Frame bytes -> pymavlink message
# ---------------------------------------------------------------------------------------


def _formats(fmt: str) -> list[str]:
    """Split a struct format ('<QfffB16s') into its items, for the string-field check."""
    out, num = [], ""
    for ch in fmt.lstrip("<>=!@"):
        if ch.isdigit():
            num += ch
        else:
            out.append(num + ch)
            num = ""
    return out


def _picker(cls):
    """A function of the unpacked payload tuple (wire order) that returns the message's
    fields in its constructor's order, as ``MAVLink.decode`` shapes them: an array field as
    a list, a text field (one bytes item) with its trailing NULs stripped. Written out per
    class once (as ``dataclasses`` writes its ``__init__``): one tuple display a frame."""
    lengths, orders = list(cls.lengths), tuple(cls.orders)
    items = cls.unpacker.unpack(bytes(cls.unpacker.size))  # the item kinds (bytes or numbers)
    flat = sum(lengths) == len(lengths)
    exprs = []
    for order in orders:
        tip = order if flat else sum(lengths[:order])
        n = 1 if flat else lengths[order]
        if isinstance(items[tip], bytes):
            exprs.append(f"t[{tip}].rstrip(NUL)")
        elif n == 1:
            exprs.append(f"t[{tip}]")
        else:
            exprs.append(f"list(t[{tip}:{tip + n}])")
    env: dict = {"NUL": b"\x00"}
    exec(f"def pick(t):\n    return ({', '.join(exprs)},)\n", env)  # noqa: S102 -- from the class's own tables
    return env["pick"]


class FrameDecoder:
    """Frame bytes -> pymavlink message, field for field what ``MAVLink.decode`` builds."""

    def __init__(self, dialect=None) -> None:
        self.d = dialect or default_dialect()
        self.crc_extra: dict[int, int] = {mid: cls.crc_extra for mid, cls in self.d.mavlink_map.items()}
        self._plans: dict[int, tuple] = {}

    def plan(self, msgid: int) -> tuple:
        """(class, its unpacker, payload size, field picker, the zero padding of each trimmed
        payload length) of a message id, made at its first frame."""
        p = self._plans.get(msgid)
        if p is None:
            cls = self.d.mavlink_map[msgid]
            size = cls.unpacker.size
            p = (cls, cls.unpacker, size, _picker(cls), [bytes(size - n) for n in range(size)])
            self._plans[msgid] = p
        return p

    def decode(self, buf, start: int, end: int, hdr: int, plen: int, sig: int, msgid: int | None = None):
        """The frame buf[start:end] (header at start) as a message object."""
        if msgid is None:
            msgid = (buf[start + 5] if hdr == HEADER_V1 else
                     buf[start + 7] | (buf[start + 8] << 8) | (buf[start + 9] << 16))
        p = self._plans.get(msgid)
        cls, unpacker, csize, pick, pads = p if p is not None else self.plan(msgid)
        p0 = start + hdr
        if plen >= csize:
            t = unpacker.unpack_from(buf, p0)
        else:  # MAVLink 2 trims trailing zero bytes of the payload: pad them back
            t = unpacker.unpack(bytes(buf[p0:p0 + plen]) + pads[plen])
        m = cls(*pick(t))
        h = m._header  # the constructor made MAVLink_header(msgid); fill in the rest
        h.mlen = plen
        if hdr == HEADER_V2:
            h.incompat_flags = buf[start + 2]
            h.compat_flags = buf[start + 3]
            h.seq, h.srcSystem, h.srcComponent = buf[start + 4], buf[start + 5], buf[start + 6]
        else:
            h.seq, h.srcSystem, h.srcComponent = buf[start + 2], buf[start + 3], buf[start + 4]
        mb = m._msgbuf = bytearray(buf[start:end])
        m._payload = mb[6:end - start - 2 - sig]  # sic: what pymavlink's decode stores
        m._crc = buf[end - sig - 2] | (buf[end - sig - 1] << 8)
        return m


_HEADER_V2_PACK = struct.Struct("<BBBBBBBHB").pack


class FramePacker:
    """pymavlink message -> MAVLink 2 frame: the bytes ``msg.pack(mav)`` returns, and the
    message's ``_header``, ``_payload``, ``_msgbuf`` and ``_crc`` set as it sets them
    (fields in wire order, the payload's trailing zeros trimmed, CRC with the message's
    CRC_EXTRA), in a few struct calls instead of pymavlink's per-message objects. A signed
    link, a MAVLink 1 dialect or a message with text fields is left to ``msg.pack``."""

    def __init__(self) -> None:
        self._plans: dict[type, tuple | None] = {}

    @staticmethod
    def _plan(cls) -> tuple | None:
        import sys

        dialect = sys.modules.get(cls.__module__)
        if (dialect is None or float(getattr(dialect, "WIRE_PROTOCOL_VERSION", "1.0")) != 2.0
                or any(f.endswith("s") for f in _formats(cls.unpacker.format))):
            return None
        names, lengths = list(cls.ordered_fieldnames), list(cls.lengths)
        arrays = [(n, L) for n, L in zip(names, lengths)]
        flat = all(L == 1 for L in lengths)
        get = operator.attrgetter(*names) if flat and len(names) > 1 else None
        return cls.unpacker.pack, cls.crc_extra, get, arrays

    def pack(self, msg, mav) -> bytes:
        cls = type(msg)
        plan = self._plans.get(cls, False)
        if plan is False:
            plan = self._plans[cls] = self._plan(cls)
        if plan is None or mav.signing.sign_outgoing:
            return msg.pack(mav)
        pack, crc_extra, get, arrays = plan
        if get is not None:
            payload = pack(*get(msg))
        else:
            vals = []
            for name, n in arrays:
                v = getattr(msg, name)
                if n == 1:
                    vals.append(v)
                else:
                    vals.extend(v[:n])
            payload = pack(*vals)
        plen = len(payload)
        while plen > 1 and payload[plen - 1] == 0:  # MAVLink 2 trims trailing zero bytes
            plen -= 1
        if plen != len(payload):
            payload = payload[:plen]
        h = msg._header
        h.mlen, h.incompat_flags, h.compat_flags = plen, 0, 0
        h.seq, h.srcSystem, h.srcComponent = mav.seq, mav.srcSystem, mav.srcComponent
        mid = h.msgId
        buf = bytearray(_HEADER_V2_PACK(MAGIC_V2, plen, 0, 0, mav.seq, mav.srcSystem, mav.srcComponent,
                                        mid & 0xFFFF, mid >> 16))
        buf += payload
        crc = x25crc(bytes(buf[1:]) + bytes((crc_extra,)))
        buf.append(crc & 0xFF)
        buf.append(crc >> 8)
        msg._payload = payload
        msg._crc = crc
        msg._msgbuf = buf
        return bytes(buf)


# ---------------------------------------------------------------------------------------
# The live stream
# ---------------------------------------------------------------------------------------

_ROWS = 1024  # rows per scan call; a longer read takes several calls


class StreamParser:
    """MAVLink bytes in, pymavlink messages out, as ``MAVLink.parse_buffer`` with robust
    parsing delivers them (module docstring), one parser per byte stream.

    ``codec``: the pymavlink ``MAVLink`` whose ``signing`` state (key, stream timestamps,
    unsigned allow-list) and ``check_signature`` judge signed frames; None: no signing.
    ``bad`` counts refused bytes (junk runs, bad CRCs, unknown incompat flags, frames that
    cannot be built); ``rejected`` collects frames refused by the signing rules until the
    caller takes them."""

    def __init__(self, decoder: FrameDecoder | None = None, codec=None) -> None:
        self.decoder = decoder or FrameDecoder()
        self.codec = codec
        self._extra = crc_extra_table(self.decoder.crc_extra)
        self._out = np.zeros((_ROWS, 7), dtype=np.int64)
        self._rest = b""  # the start of a frame not yet whole
        self.bad = 0
        self.rejected: list[tuple[str, int, int, int]] = []

    def warm(self) -> None:
        """Load the compiled scan now (numba's first call in a process takes most of a
        second), not when the first frame arrives."""
        k_stream(np.frombuffer(b"\x00", dtype=np.uint8), 0, self._extra, self._out)  # as feed calls it

    @property
    def pending(self) -> int:
        """Bytes of a partial frame kept for the next ``feed``."""
        return len(self._rest)

    def feed(self, data) -> list:
        """The messages completed by ``data`` (bytes read from the stream), in order."""
        buf = self._rest + bytes(data) if self._rest else bytes(data)
        if not buf:
            return []
        arr = np.frombuffer(buf, dtype=np.uint8)
        out = self._out
        signing = self.codec.signing if self.codec is not None else None
        keyed = signing is not None and signing.secret_key is not None
        dec = self.decoder.decode
        msgs = []
        i = 0
        while True:
            k, i = k_stream(arr, i, self._extra, out)
            for ev, s, e, hdr, plen, sig, mid in out[:k].tolist():
                if ev == EV_FRAME:
                    sig_ok = False
                    if keyed:
                        sig_ok = self._signature_ok(buf, s, e, sig, mid)
                        if sig_ok is None:
                            continue
                    try:
                        m = dec(buf, s, e, hdr, plen, sig, mid)
                    except Exception:  # a payload its class refuses: pymavlink's BAD_DATA too
                        self.bad += 1
                        continue
                    if sig_ok:
                        m._signed = True
                        m._link_id = buf[e - SIGNATURE_LEN]
                    msgs.append(m)
                elif ev == EV_UNKNOWN:
                    msgs.append(self.decoder.d.MAVLink_unknown(mid, bytearray(buf[s:e])))
                else:
                    self.bad += 1
            if k < _ROWS:
                break
        self._rest = buf[i:]
        return msgs

    def _signature_ok(self, buf, s: int, e: int, sig: int, mid: int) -> bool | None:
        """pymavlink's signing rule for a good frame (MAVLink.decode): True signed and
        accepted, False unsigned but allowed, None refused (and listed in ``rejected``)."""
        codec = self.codec
        allow = codec.signing.allow_unsigned_callback
        sysid, compid = (buf[s + 5], buf[s + 6]) if buf[s] == MAGIC_V2 else (buf[s + 3], buf[s + 4])
        if sig:
            codec.sig_failure = ""
            if codec.check_signature(buf[s:e], sysid, compid):
                return True
        if allow is not None and allow(codec, mid):
            return False
        if sig:
            kind = "replayed" if codec.sig_failure == "replayed" else "bad_signature"
        else:
            kind = "unsigned"
        self.rejected.append((kind, sysid, compid, mid))
        return None
