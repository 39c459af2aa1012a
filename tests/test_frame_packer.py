"""The link's frame packer (link/framing.FramePacker) against pymavlink's ``msg.pack``:
every message of the dialect with seeded random field values, whole and with a zero tail
(MAVLink 2 trims it), packed by both with the same sequence number and ids -- the same
bytes, and the message left with the same header, payload, frame and CRC."""
from __future__ import annotations

import numpy as np

from sitl_ctl.link.connection import mavlink as M
from sitl_ctl.link.framing import FramePacker
from sitl_ctl.link.signing import passphrase_to_key, signing_timestamp


def _decoded_twice(mid: int, payload: bytes):
    """Two equal message objects of id ``mid`` from ``payload`` (pymavlink's own decode)."""
    cls = M.mavlink_map[mid]
    out = []
    for _ in range(2):
        rx = M.MAVLink(None)
        f = bytearray((0xFD, len(payload), 0, 0, 7, 1, 1, mid & 0xFF, (mid >> 8) & 0xFF, mid >> 16)) + payload
        crc = M.x25crc(f[1:])
        crc.accumulate(bytes((cls.crc_extra,)))
        f += bytes((crc.crc & 0xFF, crc.crc >> 8))
        out.append(rx.decode(f))
    return out


def _mav(seq: int, key: bytes | None = None):
    mav = M.MAVLink(None, srcSystem=255, srcComponent=191)
    mav.seq = seq
    if key is not None:
        mav.signing.secret_key = key
        mav.signing.sign_outgoing = True
        mav.signing.timestamp = signing_timestamp(1_700_000_000.0)
    return mav


def _same_state(a, b) -> None:
    ha, hb = a._header, b._header
    assert (ha.mlen, ha.seq, ha.srcSystem, ha.srcComponent, ha.msgId, ha.incompat_flags, ha.compat_flags) == (
        hb.mlen, hb.seq, hb.srcSystem, hb.srcComponent, hb.msgId, hb.incompat_flags, hb.compat_flags)
    assert bytes(a._payload) == bytes(b._payload) and a._crc == b._crc and bytes(a._msgbuf) == bytes(b._msgbuf)


def test_every_message_packs_as_pymavlink_packs_it():
    rng = np.random.default_rng(31)
    packer = FramePacker()
    n = 0
    for mid, cls in sorted(M.mavlink_map.items()):
        size = cls.unpacker.size
        for cut in (size, max(1, size // 2), 1):
            payload = rng.bytes(cut) + bytes(size - cut)
            theirs, ours = _decoded_twice(mid, payload)
            seq = int(rng.integers(256))
            want = theirs.pack(_mav(seq))
            got = packer.pack(ours, _mav(seq))
            assert type(got) is bytes and got == want, cls.__name__
            _same_state(ours, theirs)
            n += 1
    assert n == 3 * len(M.mavlink_map)


def test_the_commands_we_send_pack_as_pymavlink_packs_them_and_a_signed_link_is_left_to_pymavlink():
    from sitl_ctl.link import encode

    key = passphrase_to_key("packer")
    packer = FramePacker()
    rng = np.random.default_rng(32)
    for k in range(500):
        if k % 2:
            ch = {1: float(rng.uniform(900, 2100)), 2: float(rng.uniform(900, 2100)), 12: 1500.0}
            msgs = [encode.rc_override(1, 1, ch), encode.rc_override(1, 1, ch)]
        else:
            w = rng.normal(0.0, 1.0, 3)
            th = float(rng.uniform(0, 1))
            msgs = [encode.attitude_target_rates(1, 1, w, th, k), encode.attitude_target_rates(1, 1, w, th, k)]
        for signed in (None, key):
            a, b = (encode.rc_release(1, 1), encode.rc_release(1, 1)) if k % 7 == 0 else msgs
            assert packer.pack(b, _mav(k % 256, signed)) == a.pack(_mav(k % 256, signed))
            if signed is None:
                _same_state(a, b)
