"""MAVLink 2 message signing: keys, who may stay unsigned, and putting a key on a vehicle.

A signed MAVLink 2 frame carries 13 more bytes: a link id, a 48-bit timestamp (10 us units
since 2015-01-01 UTC, rising on every frame of a stream) and the first 6 bytes of
SHA-256(key + frame + link id + timestamp). A receiver that holds the key believes a frame
only if the signature matches and its timestamp is newer than the last one of that
(link id, system, component) stream, or, for a stream it has not seen yet, no more than a
minute older than its own clock. Signing authenticates; it does not encrypt.

What the autopilots do (the embedded vehicle follows ArduPilot):

- ArduPilot (libraries/GCS_MAVLink/GCS_Signing.cpp) keeps one key for every link, set with
  SETUP_SIGNING and stored with its timestamp; on load its clock starts one minute past the
  stored timestamp (a replayed old frame is too old). SETUP_SIGNING is ignored while armed
  ("Won't setup signing when armed"); an all-zero key with timestamp 0 turns signing off.
  With a key, everything it sends is signed, and it takes unsigned frames only on SERIAL0
  (channel 0, USB on a board, TCP 5760 in SITL) or for RADIO_STATUS and RADIO (radios do not
  sign). So the key is provisioned over SERIAL0/USB, or signed with the current key.
- PX4 (src/modules/mavlink/mavlink_sign_control.cpp) stores the key from SETUP_SIGNING;
  MAV_SIGN_CFG decides whether USB stays open; RADIO_STATUS, ADSB_VEHICLE and COLLISION are
  always accepted unsigned.

Our side (``sitl-ctl fly --signing-key`` / ``--signing-passphrase``): every frame we send is
signed; from the vehicle only correctly signed frames are believed, except RADIO_STATUS and
RADIO (MAVProxy's allow list); the rest are dropped and counted (``Link.stats``). A
passphrase becomes a key as MAVProxy's ``signing setup``/``signing key`` make it:
SHA-256 of its ASCII bytes, so both tools derive the same key from the same words.
"""
from __future__ import annotations

import hashlib
import re
import time
from dataclasses import dataclass, field
from pathlib import Path

from pymavlink.dialects.v20 import ardupilotmega as mavlink

__all__ = ["Signing", "passphrase_to_key", "load_key", "key_from_options", "signing_timestamp",
           "ACCEPT_UNSIGNED_GCS", "ACCEPT_UNSIGNED_ARDUPILOT", "ACCEPT_UNSIGNED_PX4", "setup_signing_message",
           "EPOCH_2015_UNIX_S", "KEY_LOAD_ADVANCE"]

EPOCH_2015_UNIX_S = 1420070400  # 2015-01-01 00:00:00 UTC, the signing clock's zero
KEY_LOAD_ADVANCE = 60 * 100 * 1000  # ArduPilot's clock starts 1 min (10 us units) past the stored timestamp
_TS_MAX = (1 << 48) - 1

# Messages taken unsigned while signing is on.
ACCEPT_UNSIGNED_GCS = frozenset((mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO))  # MAVProxy
ACCEPT_UNSIGNED_ARDUPILOT = frozenset((mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_RADIO))
ACCEPT_UNSIGNED_PX4 = frozenset((mavlink.MAVLINK_MSG_ID_RADIO_STATUS, mavlink.MAVLINK_MSG_ID_ADSB_VEHICLE,
                                 mavlink.MAVLINK_MSG_ID_COLLISION))


def signing_timestamp(t_unix_s: float | None = None) -> int:
    """The signing clock at ``t_unix_s`` (default now): 10 us units since 2015-01-01 UTC."""
    t = time.time() if t_unix_s is None else float(t_unix_s)
    return min(_TS_MAX, int(max(0.0, t - EPOCH_2015_UNIX_S) * 100_000))


def passphrase_to_key(passphrase: str) -> bytes:
    """SHA-256 of the passphrase's ASCII bytes: MAVProxy's passphrase_to_key. Non-ASCII text
    is refused (MAVProxy cannot encode it, so it could never derive the same key)."""
    if not passphrase:
        raise ValueError("the signing passphrase is empty")
    try:
        raw = passphrase.encode("ascii")
    except UnicodeEncodeError:
        raise ValueError("the signing passphrase must be ASCII (MAVProxy derives its key from the ASCII "
                         "bytes; other text would give a key no other tool can reproduce)") from None
    return hashlib.sha256(raw).digest()


_HEX64 = re.compile(r"[0-9a-fA-F]{64}")


def _check_key(key: bytes, where: str) -> bytes:
    if len(key) != 32:
        raise ValueError(f"{where}: a signing key is 32 bytes, got {len(key)}")
    if not any(key):
        raise ValueError(f"{where}: an all-zero key means 'signing off' to ArduPilot and PX4, not a key")
    return bytes(key)


def load_key(spec: str) -> bytes:
    """A 32-byte key from ``spec``: a file holding the 32 raw bytes or 64 hex digits (the
    form ``openssl rand -hex 32`` writes), or the 64 hex digits themselves."""
    text = str(spec).strip()
    p = Path(text).expanduser()
    if p.is_file():
        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise ValueError(f"--signing-key: cannot read {p}: {exc.strerror or exc}") from None
        if len(raw) == 32:
            return _check_key(raw, f"--signing-key {p}")
        try:
            t = raw.decode("ascii").strip()
        except UnicodeDecodeError:
            t = ""
        if _HEX64.fullmatch(t):
            return _check_key(bytes.fromhex(t), f"--signing-key {p}")
        raise ValueError(f"--signing-key: {p} holds {len(raw)} bytes: expected 32 raw bytes or 64 hex digits")
    if p.exists():
        raise ValueError(f"--signing-key: {p} is not a file")
    if _HEX64.fullmatch(text):
        return _check_key(bytes.fromhex(text), "--signing-key")
    raise ValueError(f"--signing-key: {text[:20] + '...' if len(text) > 20 else text!r} is neither a file nor "
                     "64 hex digits")


def key_from_options(key_spec: str | None, passphrase: str | None) -> bytes | None:
    """The key of ``--signing-key`` or ``--signing-passphrase`` (not both), or None."""
    if key_spec is not None and passphrase is not None:
        raise ValueError("give --signing-key or --signing-passphrase, not both")
    if key_spec is not None:
        return load_key(key_spec)
    if passphrase is not None:
        return passphrase_to_key(passphrase)
    return None


@dataclass(frozen=True)
class Signing:
    """One link's signing: the key, our link id, the clock to start from (None: now), and
    the message ids still taken unsigned. ``repr`` shows a fingerprint, never the key."""

    key: bytes = field(repr=False)
    link_id: int = 0
    initial_timestamp: int | None = None
    accept_unsigned: frozenset = ACCEPT_UNSIGNED_GCS

    def __post_init__(self):
        _check_key(bytes(self.key), "signing")
        if not 0 <= int(self.link_id) <= 255:
            raise ValueError(f"signing link id must be 0..255, got {self.link_id}")
        if self.initial_timestamp is not None and not 0 <= int(self.initial_timestamp) <= _TS_MAX:
            raise ValueError("signing initial timestamp out of the 48-bit range")

    @property
    def fingerprint(self) -> str:
        """8 hex digits that name the key in logs (SHA-256 of it; the key cannot be recovered)."""
        return hashlib.sha256(b"sitl-ctl key id" + self.key).hexdigest()[:8]

    def __repr__(self) -> str:
        return f"Signing(key={self.fingerprint}, link_id={self.link_id})"

    def to_json(self) -> dict:
        return {"key_id": self.fingerprint, "link_id": int(self.link_id),
                "accept_unsigned": sorted(mavlink.mavlink_map[i].msgname for i in self.accept_unsigned
                                          if i in mavlink.mavlink_map)}


def setup_signing_message(target_system: int, target_component: int, key: bytes | None,
                          initial_timestamp: int | None = None):
    """SETUP_SIGNING carrying ``key`` (None: all zeros with timestamp 0, which turns signing off)."""
    if key is None:
        return mavlink.MAVLink_setup_signing_message(int(target_system), int(target_component), [0] * 32, 0)
    key = _check_key(bytes(key), "SETUP_SIGNING")
    ts = signing_timestamp() if initial_timestamp is None else int(initial_timestamp)
    return mavlink.MAVLink_setup_signing_message(int(target_system), int(target_component), list(key), ts)


def provision(url: str, key: bytes, source_system: int = 255, timeout_s: float = 10.0,
              notice=None, connect_timeout_s: float = 10.0) -> dict:
    """Put ``key`` on the vehicle at ``url`` with SETUP_SIGNING, as MAVProxy's ``signing
    setup`` does, and check that it took: the vehicle's frames must then carry a correct
    signature. Returns what was done (``key_id``, ``timestamp``: the last signing time used,
    for the next link to start after it); raises ValueError with the reason when it did not
    take. ArduPilot takes SETUP_SIGNING only disarmed, and, once it signs, only signed with
    its current key or unsigned on SERIAL0 (USB; TCP 5760 in SITL)."""
    from sitl_ctl.link.connection import open_link

    say = notice or (lambda _text: None)
    signing = Signing(key)
    with open_link(url, source_system=source_system, connect_timeout_s=connect_timeout_s) as link:
        info = link.wait_heartbeat(timeout_s)
        if info.armed:
            raise ValueError(f"--signing-setup: the vehicle is armed ({info.describe()}); ArduPilot takes a "
                             "signing key only disarmed: provision it on the ground")
        t0 = signing_timestamp()
        # our clock starts where the vehicle's will (a minute past t0), so our next frames are
        # not older than its own when it checks them
        link.set_signing(Signing(key, initial_timestamp=t0 + KEY_LOAD_ADVANCE))
        say(f"signing: SETUP_SIGNING to {info.describe()} (key {signing.fingerprint})")
        msg = setup_signing_message(link.target_system, link.target_component or 1, key, t0)
        tsys, tcomp = link.target_system, link.target_component
        seen = None
        deadline_s = min(timeout_s, 5.0)
        for _attempt in range(3):  # SETUP_SIGNING has no ACK: resend until signed frames come back
            link.send(msg)
            seen = link.wait_for(lambda m: m.get_signed() and m.get_srcSystem() == tsys
                                 and m.get_srcComponent() == tcomp, deadline_s / 3)
            if seen is not None:
                break
        if seen is None:
            rej = dict(link.stats.rejected)
            if rej.get("bad_signature") or rej.get("replayed"):
                why = ("its frames are signed with another key: provision over SERIAL0/USB (TCP 5760 in SITL), "
                       "or sign with its current key")
            elif rej.get("unsigned"):
                why = "it still sends unsigned frames: it did not take the key (does it implement signing?)"
            else:
                why = "nothing came back from it"
            raise ValueError(f"--signing-setup: the vehicle did not take the key within {deadline_s:g} s: {why} "
                             f"(dropped {rej or 'nothing'})")
        ts = int(link.mav.signing.timestamp)
    say(f"signing: the vehicle signs with key {signing.fingerprint}")
    return {"key_id": signing.fingerprint, "timestamp": ts, "url": url}
