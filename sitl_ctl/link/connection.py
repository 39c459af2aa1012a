"""MAVLink transport: connection strings, a non-blocking link, our heartbeat, and the tlog.

``open_link(url)`` takes the connection strings MAVProxy users write::

    udpin:0.0.0.0:14550     listen for UDP; reply to the peers that sent a MAVLink message
                            (once locked onto the vehicle: to the vehicle only)
    udp:0.0.0.0:14550       same as udpin (MAVProxy's reading of a bare udp:)
    udpout:127.0.0.1:14550  send UDP to host:port; accept replies (once locked: the vehicle's)
    tcp:127.0.0.1:5760      connect to a TCP server (ArduPilot SITL's SERIAL0)
    tcpin:0.0.0.0:5760      listen for TCP clients (several at once)
    /dev/ttyACM0,921600     serial port and baud (COM3,57600 on Windows)

It speaks MAVLink 2 with the ``ardupilotmega`` dialect. Received bytes are parsed by
``framing.StreamParser`` (the compiled frame scanner the tlog reader uses; it delivers what
pymavlink's parser would), messages are pymavlink's objects and pymavlink packs what we send;
the sockets are our own so that nothing ever blocks, prints, or reconnects behind our back.
A client's link believes only the vehicle it locked onto, and with a key only signed frames
(``Link``; keys and policies in ``signing.py``).

``Link.recv_nonblocking()`` never blocks: it drains whatever bytes the OS holds, parses
them, writes each message to the tlog and returns ``[(t_rx_s, msg), ...]`` with
``t_rx_s`` = ``time.monotonic()`` at the read. Call it from an asyncio reader
(``loop.add_reader(link.fileno(), ...)``) or once per tick. It also sends our own
HEARTBEAT when one is due (1 Hz, as MAV_TYPE_ONBOARD_CONTROLLER / MAV_AUTOPILOT_INVALID),
so a loop that calls it regularly needs no separate heartbeat task.

The setup helpers (``wait_heartbeat``, ``set_message_interval``, ``command_long``, and the
parameter client in ``params.py``) exist in a blocking form (before the loop starts) and an
``*_async`` form (inside the loop). Messages they read while waiting are not lost: they are
kept and handed out by the next ``recv_nonblocking()``.

tlog: the format MAVProxy writes and ``mavlogdump.py`` reads: per message, an 8-byte
big-endian timestamp in microseconds of the UNIX epoch, then the raw MAVLink packet.
Traffic in and out goes to the same file. Records are buffered whole and written with
one ``os.write`` when 0.2 s or 32 KiB have accumulated, on ``flush()``/``close()``, and at
interpreter exit: a process that dies abruptly leaves a file that ends on a record
boundary, losing at most the last 0.2 s.
"""
from __future__ import annotations

import errno
import hashlib
import hmac
import math
import os
import select
import socket
import struct
import sys
import time
from collections import deque
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable

from sitl_ctl.link.framing import FrameDecoder, FramePacker, StreamParser
from sitl_ctl.replay.tlog import TlogWriter

os.environ["MAVLINK20"] = "1"  # before mavutil is imported anywhere: MAVLink 2 framing
os.environ.setdefault("MAVLINK_DIALECT", "ardupilotmega")  # mavutil's dialect when it is imported
from pymavlink.dialects.v20 import ardupilotmega as mavlink  # noqa: E402

# pymavlink.mavutil (its connection classes, ~0.3 s to import) is needed only for the mode
# names of a heartbeat: imported when a Link is made (never in the receive path), so that
# reading a tlog does not pay for it. Imported after this point it takes the v2
# ardupilotmega dialect by itself (the two variables above); imported before, it is set here.
if "pymavlink.mavutil" in sys.modules:
    sys.modules["pymavlink.mavutil"].set_dialect("ardupilotmega")


def _mavutil():
    from pymavlink import mavutil

    return mavutil

MAV_COMP_ID_ONBOARD_COMPUTER = mavlink.MAV_COMP_ID_ONBOARD_COMPUTER  # 191

__all__ = [
    "mavlink",
    "LinkError",
    "LinkTimeout",
    "CommandAck",
    "VehicleInfo",
    "Link",
    "TlogWriter",
    "open_link",
    "parse_url",
    "vehicle_info_from_heartbeat",
    "is_vehicle_heartbeat",
]


class LinkError(ValueError):
    """A connection string that cannot be opened, or a link used after close."""


class LinkTimeout(TimeoutError):
    """The vehicle did not answer in time."""


# ---------------------------------------------------------------------------------------
# What the vehicle is (from its HEARTBEAT)
# ---------------------------------------------------------------------------------------


@dataclass(frozen=True, slots=True)
class VehicleInfo:
    """A vehicle's HEARTBEAT, decoded. ``t_s`` is the receive time (HEARTBEAT has no clock)."""

    t_s: float
    system_id: int
    component_id: int
    autopilot: str  # "ardupilot", "px4", or "other"
    autopilot_id: int  # MAV_AUTOPILOT
    mav_type: int  # MAV_TYPE
    type_name: str  # e.g. "QUADROTOR"
    base_mode: int
    custom_mode: int
    mode_name: str  # e.g. "STABILIZE", "ALT_HOLD", "GUIDED_NOGPS"; "MODE(n)" if unknown
    armed: bool
    system_status: int  # MAV_STATE

    @property
    def is_ardupilot(self) -> bool:
        return self.autopilot == "ardupilot"

    @property
    def is_px4(self) -> bool:
        return self.autopilot == "px4"

    def describe(self) -> str:
        return (f"{self.autopilot} {self.type_name} sysid {self.system_id} comp {self.component_id}, "
                f"mode {self.mode_name}, {'armed' if self.armed else 'disarmed'}")


_NON_VEHICLE_TYPES = frozenset((mavlink.MAV_TYPE_GCS, mavlink.MAV_TYPE_GIMBAL, mavlink.MAV_TYPE_ADSB,
                                mavlink.MAV_TYPE_ONBOARD_CONTROLLER, mavlink.MAV_TYPE_CAMERA))


def is_vehicle_heartbeat(msg) -> bool:
    """True for an autopilot's HEARTBEAT (not a GCS, gimbal, camera or companion computer)."""
    if msg.get_type() != "HEARTBEAT":
        return False
    if msg.get_srcComponent() == mavlink.MAV_COMP_ID_GIMBAL:
        return False
    return msg.type not in _NON_VEHICLE_TYPES and msg.autopilot != mavlink.MAV_AUTOPILOT_INVALID


def _type_name(mav_type: int) -> str:
    entry = mavlink.enums["MAV_TYPE"].get(mav_type)
    return entry.name.removeprefix("MAV_TYPE_") if entry is not None else f"TYPE({mav_type})"


def vehicle_info_from_heartbeat(msg, t_s: float) -> VehicleInfo:
    if msg.autopilot == mavlink.MAV_AUTOPILOT_ARDUPILOTMEGA:
        autopilot = "ardupilot"
    elif msg.autopilot == mavlink.MAV_AUTOPILOT_PX4:
        autopilot = "px4"
    else:
        autopilot = "other"
    try:
        mode_name = _mavutil().mode_string_v10(msg)
    except Exception:  # pymavlink's tables do not cover every type/mode pair
        mode_name = f"MODE({msg.custom_mode})"
    return VehicleInfo(
        t_s=t_s,
        system_id=msg.get_srcSystem(),
        component_id=msg.get_srcComponent(),
        autopilot=autopilot,
        autopilot_id=int(msg.autopilot),
        mav_type=int(msg.type),
        type_name=_type_name(int(msg.type)),
        base_mode=int(msg.base_mode),
        custom_mode=int(msg.custom_mode),
        mode_name=str(mode_name),
        armed=bool(msg.base_mode & mavlink.MAV_MODE_FLAG_SAFETY_ARMED),
        system_status=int(msg.system_status),
    )


@dataclass(frozen=True, slots=True)
class CommandAck:
    """The answer to a COMMAND_LONG. ``result`` is a MAV_RESULT, or None when nothing came back."""

    command: int
    result: int | None
    attempts: int

    @property
    def accepted(self) -> bool:
        return self.result == mavlink.MAV_RESULT_ACCEPTED

    @property
    def result_name(self) -> str:
        if self.result is None:
            return "NO_ACK"
        entry = mavlink.enums["MAV_RESULT"].get(self.result)
        return entry.name.removeprefix("MAV_RESULT_") if entry is not None else str(self.result)


# ---------------------------------------------------------------------------------------
# Transports: non-blocking, never print, never reconnect by themselves
# ---------------------------------------------------------------------------------------

_READ_CHUNK = 65536


class _Transport:
    kind = "?"

    def fileno(self) -> int | None:
        raise NotImplementedError

    def read(self) -> bytes:
        raise NotImplementedError

    def read_from(self) -> list[tuple[object, bytes]]:
        """What arrived, as (source, bytes): the sender's address for UDP and a TCP server's
        clients (each parsed on its own, so that one peer's bytes never complete another's
        frame), None for a transport with a single peer."""
        data = self.read()
        return [(None, data)] if data else []

    def write(self, buf: bytes, to=None) -> None:
        """Send ``buf``; ``to`` (a source from read_from) limits it to that peer."""
        raise NotImplementedError

    def close(self) -> None:
        raise NotImplementedError

    @property
    def has_peer(self) -> bool:
        return True

    @property
    def local_address(self) -> tuple[str, int] | None:
        return None


class _SocketTransport(_Transport):
    """A transport over one socket ``self.sock``."""

    sock: socket.socket

    def fileno(self):
        return self.sock.fileno()

    def close(self):
        self.sock.close()

    @property
    def local_address(self):
        return self.sock.getsockname()


def _recv_datagrams(sock: socket.socket) -> list[tuple[tuple[str, int], bytes]]:
    """Every datagram waiting on ``sock`` (up to _READ_CHUNK bytes) as (sender, data).
    ICMP errors (nobody listening yet) surface as ECONNREFUSED/ECONNRESET on some systems
    and are skipped."""
    out = []
    n = 0
    while n < _READ_CHUNK:
        try:
            data, addr = sock.recvfrom(65535)
        except (BlockingIOError, InterruptedError):
            break
        except OSError as e:
            if e.errno in (errno.ECONNREFUSED, errno.ECONNRESET):
                continue
            raise
        if data:
            out.append((addr, data))
            n += len(data)
    return out


def _send_bounded(sock: socket.socket, buf: bytes, max_wait_s: float = 0.05) -> None:
    """Send all of ``buf`` on a non-blocking stream socket, waiting for room in the kernel
    buffer at most ``max_wait_s``, never long: the rest is dropped (a slow peer loses a
    packet, the loop keeps its rate). OSError propagates (the peer is gone)."""
    view = memoryview(buf)
    t_end = time.monotonic() + max_wait_s
    while view:
        try:
            view = view[sock.send(view):]
        except (BlockingIOError, InterruptedError):
            if time.monotonic() > t_end:
                return
            select.select([], [sock], [], 0.005)


def _bound_socket(sock_type: int, host: str, port: int) -> socket.socket:
    """A non-blocking socket bound to (host, port), the address reusable at once."""
    sock = socket.socket(socket.AF_INET, sock_type)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.setblocking(False)
    return sock


def _split_host_port(rest: str, url: str) -> tuple[str, int]:
    host, sep, port = rest.rpartition(":")
    if not sep or not host:
        raise LinkError(f"{url!r}: expected host:port after the scheme")
    try:
        port_n = int(port)
    except ValueError:
        raise LinkError(f"{url!r}: port {port!r} is not a number") from None
    if not 0 <= port_n <= 65535:
        raise LinkError(f"{url!r}: port {port_n} out of range")
    return host, port_n


class _UdpIn(_SocketTransport):
    """Bound UDP socket; replies go to every peer that sent us a MAVLink message the link
    accepted (``add_peer``), not to whoever sent a datagram (as mavutil's udpin does)."""

    kind = "udpin"
    _MAX_PEERS = 16

    def __init__(self, host: str, port: int):
        self.sock = _bound_socket(socket.SOCK_DGRAM, host, port)
        self.peers: dict[tuple[str, int], float] = {}

    def read(self) -> bytes:
        return b"".join(d for _a, d in _recv_datagrams(self.sock))

    def read_from(self):
        return _recv_datagrams(self.sock)

    def add_peer(self, addr) -> None:
        if addr not in self.peers and len(self.peers) >= self._MAX_PEERS:
            self.peers.pop(min(self.peers, key=self.peers.get))  # the longest silent goes
        self.peers[addr] = time.monotonic()

    def write(self, buf: bytes, to=None) -> None:
        for addr in ([to] if to is not None else list(self.peers)):
            try:
                self.sock.sendto(buf, addr)
            except (BlockingIOError, InterruptedError):
                pass  # kernel buffer full: drop, as UDP would
            except OSError:
                self.peers.pop(addr, None)

    @property
    def has_peer(self) -> bool:
        return bool(self.peers)


class _UdpOut(_SocketTransport):
    kind = "udpout"

    def __init__(self, host: str, port: int):
        self.dest = (socket.gethostbyname(host), port)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("0.0.0.0" if self.dest[0] != "127.0.0.1" else "127.0.0.1", 0))
        self.sock.setblocking(False)

    def read(self) -> bytes:
        return b"".join(d for _a, d in _recv_datagrams(self.sock))

    def read_from(self):
        return _recv_datagrams(self.sock)  # replies from anyone: the link's lock picks the vehicle

    def write(self, buf: bytes, to=None) -> None:
        try:
            self.sock.sendto(buf, self.dest)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError as e:
            if e.errno not in (errno.ECONNREFUSED, errno.ECONNRESET):
                raise


class _TcpClient(_SocketTransport):
    kind = "tcp"

    def __init__(self, host: str, port: int, connect_timeout_s: float = 10.0):
        deadline = time.monotonic() + connect_timeout_s
        last_err: Exception | None = None
        while True:
            self.sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            self.sock.settimeout(max(0.1, min(1.0, deadline - time.monotonic())))
            try:
                self.sock.connect((host, port))
                break
            except OSError as e:
                last_err = e
                self.sock.close()
                if time.monotonic() >= deadline:
                    raise LinkError(f"tcp:{host}:{port}: cannot connect within {connect_timeout_s:g} s ({e}): "
                                    "is the vehicle (SITL) running and listening there?") from e
                time.sleep(0.1)
        del last_err
        self.sock.setblocking(False)
        self.sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self.eof = False

    def fileno(self):
        return None if self.eof else self.sock.fileno()

    def read(self) -> bytes:
        if self.eof:
            return b""
        out = bytearray()
        while len(out) < _READ_CHUNK:
            try:
                data = self.sock.recv(_READ_CHUNK)
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self.eof = True
                break
            if not data:
                self.eof = True
                break
            out += data
        return bytes(out)

    def write(self, buf: bytes, to=None) -> None:
        if self.eof:
            return
        try:
            _send_bounded(self.sock, buf)
        except OSError:
            self.eof = True

    @property
    def has_peer(self) -> bool:
        return not self.eof


class _TcpServer(_Transport):
    """Listening TCP socket accepting any number of clients; writes go to all of them."""

    kind = "tcpin"

    def __init__(self, host: str, port: int):
        self.listener = _bound_socket(socket.SOCK_STREAM, host, port)
        self.listener.listen(8)
        self.clients: list[socket.socket] = []
        self._addr: dict[socket.socket, tuple] = {}
        self._next_accept = 0.0

    def fileno(self):
        return self.listener.fileno()

    def fds(self) -> list[int]:
        return [self.listener.fileno()] + [c.fileno() for c in self.clients]

    def _accept(self) -> None:
        while True:
            try:
                c, _addr = self.listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                return
            c.setblocking(False)
            c.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.clients.append(c)
            self._addr[c] = _addr

    def read(self) -> bytes:
        return b"".join(d for _a, d in self.read_from())

    def read_from(self):
        now = time.monotonic()
        if now >= self._next_accept:  # a failed accept() is a syscall: look for newcomers at 50 Hz
            self._next_accept = now + 0.02
            self._accept()
        out = []
        total = 0
        for c in list(self.clients):
            got = bytearray()
            while total + len(got) < _READ_CHUNK:
                try:
                    data = c.recv(_READ_CHUNK)
                except (BlockingIOError, InterruptedError):
                    break
                except OSError:
                    data = b""
                if not data:
                    if got:
                        out.append((self._addr.get(c), bytes(got)))
                        got = bytearray()
                    self._drop(c)
                    break
                got += data
            if got:
                out.append((self._addr.get(c), bytes(got)))
                total += len(got)
        return out

    def _drop(self, c) -> None:
        try:
            c.close()
        finally:
            if c in self.clients:
                self.clients.remove(c)
            self._addr.pop(c, None)

    def write(self, buf: bytes, to=None) -> None:
        for c in list(self.clients):
            if to is not None and self._addr.get(c) != to:
                continue
            try:
                _send_bounded(c, buf)  # a slow client loses this packet; the others do not wait long
            except OSError:
                self._drop(c)

    def close(self):
        for c in list(self.clients):
            self._drop(c)
        self.listener.close()

    @property
    def has_peer(self) -> bool:
        return bool(self.clients)

    @property
    def local_address(self):
        return self.listener.getsockname()


class _Serial(_Transport):
    kind = "serial"

    def __init__(self, device: str, baud: int):
        import serial  # pyserial, a pymavlink dependency

        try:
            self.port = serial.Serial(device, baud, timeout=0, write_timeout=0.05,
                                      dsrdtr=False, rtscts=False, xonxoff=False)
        except (serial.SerialException, OSError, ValueError) as e:
            raise LinkError(f"{device},{baud}: cannot open serial port ({e})") from e

    def fileno(self):
        try:
            return self.port.fileno()
        except Exception:
            return None

    def read(self) -> bytes:
        try:
            n = self.port.in_waiting
            return self.port.read(min(max(n, 0), _READ_CHUNK)) if n else b""
        except Exception:
            return b""

    def write(self, buf: bytes, to=None) -> None:
        try:
            self.port.write(buf)
        except Exception:
            pass  # a write timeout drops the packet rather than stalling the loop

    def close(self):
        self.port.close()


def parse_url(url: str) -> tuple[str, tuple]:
    """Split a MAVProxy-style connection string into (kind, args); raise LinkError if bad."""
    if not isinstance(url, str) or not url.strip():
        raise LinkError("empty connection string")
    url = url.strip()
    for scheme, kind in (("udpin:", "udpin"), ("udpout:", "udpout"), ("udp:", "udpin"),
                         ("tcpin:", "tcpin"), ("tcp:", "tcp")):
        if url.startswith(scheme):
            return kind, _split_host_port(url[len(scheme):], url)
    if ":" in url.split(",")[0] and not url.upper().startswith("COM") and not url.startswith("/"):
        raise LinkError(f"{url!r}: unknown scheme; use udpin:, udpout:, tcp:, tcpin: or a serial device")
    device, sep, baud = url.partition(",")
    baud_n = 115200
    if sep:
        try:
            baud_n = int(baud)
        except ValueError:
            raise LinkError(f"{url!r}: baud {baud!r} is not a number") from None
        if baud_n <= 0:
            raise LinkError(f"{url!r}: baud must be positive")
    return "serial", (device, baud_n)


def _open_transport(url: str, connect_timeout_s: float) -> _Transport:
    kind, args = parse_url(url)
    try:
        if kind == "udpin":
            return _UdpIn(*args)
        if kind == "udpout":
            return _UdpOut(*args)
        if kind == "tcpin":
            return _TcpServer(*args)
        if kind == "tcp":
            return _TcpClient(*args, connect_timeout_s=connect_timeout_s)
        return _Serial(*args)
    except LinkError:
        raise
    except OSError as e:
        raise LinkError(f"{url!r}: {e}") from e


# ---------------------------------------------------------------------------------------
# The link
# ---------------------------------------------------------------------------------------


class _Waiter:
    __slots__ = ("pred", "msg")

    def __init__(self, pred: Callable):
        self.pred = pred
        self.msg = None


_REJECT_SAMPLES = 8  # the first few rejected frames are described in the summary


@dataclass
class LinkStats:
    rx_messages: int = 0
    rx_bad: int = 0
    tx_messages: int = 0
    backlog_dropped: int = 0
    heartbeats_sent: int = 0
    rx_by_type: dict[str, int] = field(default_factory=dict)
    rx_signed: int = 0  # accepted frames whose signature we checked
    # frames dropped by kind: "unsigned" and "bad_signature" / "replayed" (signing on),
    # "other_source" (after the lock: not the vehicle's address or system/component id)
    rejected: dict[str, int] = field(default_factory=dict)
    rejected_by_type: dict[str, int] = field(default_factory=dict)
    rejected_first: list[dict] = field(default_factory=list)

    @property
    def rejected_total(self) -> int:
        return sum(self.rejected.values())

    def note_rejected(self, kind: str, source, sysid: int, compid: int, msg_name: str) -> None:
        self.rejected[kind] = self.rejected.get(kind, 0) + 1
        if msg_name in self.rejected_by_type or len(self.rejected_by_type) < 64:
            self.rejected_by_type[msg_name] = self.rejected_by_type.get(msg_name, 0) + 1
        if len(self.rejected_first) < _REJECT_SAMPLES:
            self.rejected_first.append({"kind": kind, "source": _source_str(source), "system_id": sysid,
                                        "component_id": compid, "message": msg_name})


def _source_str(source) -> str | None:
    if source is None:
        return None
    if isinstance(source, tuple) and len(source) >= 2:
        return f"{source[0]}:{source[1]}"
    return str(source)


def _msg_name(msg_id: int) -> str:
    t = mavlink.mavlink_map.get(msg_id)
    return t.msgname if t is not None else f"MSG({msg_id})"


_NEW_STREAM_WINDOW = 60 * 100 * 1000  # a new stream may start at most 1 min (10 us units) behind our clock


class _Codec(mavlink.MAVLink):
    """pymavlink's codec (it packs and signs what we send, and holds the signing state),
    checking a received signature the way the MAVLink C library does
    (mavlink_signature_check): the signature first, then the stream's timestamp. pymavlink
    records a stream's timestamp before it compares the signature, so one forged frame with
    a far-future timestamp would make every genuine frame of that stream look replayed.
    ``sig_failure`` says why the last refused signature was refused."""

    sig_failure = ""

    def check_signature(self, msgbuf, srcSystem, srcComponent) -> bool:
        s = self.signing
        h = hashlib.sha256()
        h.update(s.secret_key)
        h.update(msgbuf[:-6])
        if not hmac.compare_digest(h.digest()[:6], bytes(msgbuf[-6:])):
            self.sig_failure = "bad_signature"
            return False
        tlow, thigh = self.mav_sign_unpacker.unpack(msgbuf[-12:-6])
        ts = tlow + (thigh << 32)
        stream = (msgbuf[-13], srcSystem, srcComponent)
        last = s.stream_timestamps.get(stream)
        if (ts <= last) if last is not None else (ts + _NEW_STREAM_WINDOW < s.timestamp):
            self.sig_failure = "replayed"
            return False
        s.stream_timestamps[stream] = ts
        s.timestamp = max(s.timestamp, ts)
        return True


class Link:
    """A MAVLink 2 endpoint. Build it with ``open_link``.

    ``heartbeat_hz`` > 0 sends our HEARTBEAT (``heartbeat_type``/``heartbeat_autopilot``,
    default onboard controller / MAV_AUTOPILOT_INVALID) whenever one is due; the embedded
    vehicle passes 0 and sends its own.

    Who is believed:

    - ``lock_vehicle`` (a client's link): the first vehicle HEARTBEAT the link accepts locks it
      onto that sender: its address (UDP sender, TCP client; a serial port or TCP connection
      has one peer) and its system and component id. From then on only the locked sender's
      messages are handed out, everything else is dropped and counted
      (``stats.rejected["other_source"]``), and on UDP/TCP-server transports we send only to
      it. The lock lasts as long as the link. Without signing the first vehicle heard wins:
      a forger there first would be locked onto, which is what signing is for.
    - ``signing`` (``link.signing.Signing``): every frame we send is signed; a frame in is
      believed only with a correct signature on a fresh timestamp, or unsigned if its message
      id is in ``signing.accept_unsigned``; the rest are dropped and counted as "unsigned",
      "bad_signature" or "replayed". Dropped frames are not written to the tlog (replay sees
      what the session saw).

    Each source (UDP sender, TCP client) has its own parser, so a stranger's bytes can never
    complete or corrupt the vehicle's frames.
    """

    _MAX_SOURCES = 16

    def __init__(self, transport: _Transport, url: str, source_system: int = 255,
                 source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER, tlog_path: str | Path | None = None,
                 heartbeat_hz: float = 1.0,
                 heartbeat_type: int = mavlink.MAV_TYPE_ONBOARD_CONTROLLER,
                 heartbeat_autopilot: int = mavlink.MAV_AUTOPILOT_INVALID,
                 backlog_max: int = 20000, signing=None, lock_vehicle: bool = True):
        if not 1 <= int(source_system) <= 255:
            raise LinkError(f"source_system must be 1..255, got {source_system}")
        if not 0 <= int(source_component) <= 255:
            raise LinkError(f"source_component must be 0..255, got {source_component}")
        _mavutil()  # the heartbeat's mode names, loaded before the first message arrives
        self.url = url
        self._t = transport
        self.mav = _Codec(None, srcSystem=int(source_system), srcComponent=int(source_component))
        self._decoder = FrameDecoder(mavlink)
        self._pack = FramePacker().pack  # msg.pack(self.mav)'s bytes (a signed link: pymavlink's own)
        # source -> parser; all judge signatures with self.mav (its signing state)
        self._parsers: dict = {None: StreamParser(self._decoder, self.mav)}
        self._parsers[None].warm()  # the compiled scan loaded before the first message arrives
        self.lock_vehicle = bool(lock_vehicle)
        self.locked: tuple | None = None  # (source, system id, component id) of the vehicle
        self._dest = None  # where we send once locked (None: every peer)
        self.signing = None
        self.source_system = int(source_system)
        self.source_component = int(source_component)
        self.tlog: TlogWriter | None = TlogWriter(tlog_path) if tlog_path is not None else None
        self.heartbeat_hz = float(heartbeat_hz)
        self.heartbeat_type = heartbeat_type
        self.heartbeat_autopilot = heartbeat_autopilot
        self._next_heartbeat = 0.0
        self._backlog: deque = deque()
        self._backlog_max = backlog_max
        self._waiters: list[_Waiter] = []
        self.stats = LinkStats()
        self.vehicle: VehicleInfo | None = None  # newest vehicle heartbeat
        self.target_system = 0  # 0 until a vehicle heartbeat is seen
        self.target_component = 0
        self.last_heartbeat_rx_s: float | None = None
        self._closed = False
        if signing is not None:
            self.set_signing(signing)

    # -- basic I/O --------------------------------------------------------------------
    def fileno(self) -> int | None:
        """The fd to watch for input (None for a serial port without one, or a dead TCP link)."""
        return self._t.fileno()

    @property
    def local_address(self):
        return self._t.local_address

    @property
    def has_peer(self) -> bool:
        return self._t.has_peer

    @property
    def closed(self) -> bool:
        return self._closed

    # -- signing ---------------------------------------------------------------------
    def set_signing(self, signing) -> None:
        """Sign from now on with ``signing`` (a ``link.signing.Signing``), or stop (None).
        Our clock never runs back: it starts at the later of ``signing.initial_timestamp``
        (default now) and where it was."""
        from sitl_ctl.link.signing import signing_timestamp

        st = self.mav.signing
        if signing is None:
            self.signing = None
            st.secret_key, st.sign_outgoing, st.allow_unsigned_callback = None, False, None
            return
        if self.signing is None or signing.key != self.signing.key:
            st.stream_timestamps.clear()  # streams of another key say nothing about this one
        self.signing = signing
        allowed = frozenset(signing.accept_unsigned)
        st.secret_key = bytes(signing.key)
        st.sign_outgoing = True
        st.link_id = int(signing.link_id)
        st.allow_unsigned_callback = lambda _mav, msg_id: msg_id in allowed
        t0 = signing_timestamp() if signing.initial_timestamp is None else int(signing.initial_timestamp)
        st.timestamp = max(st.timestamp, t0)

    def security_summary(self) -> dict:
        """What the session summary says of this link: signing, the vehicle it locked onto,
        and what it dropped."""
        st = self.stats
        lk = self.locked
        return {
            "signing": self.signing.to_json() if self.signing is not None else None,
            "locked_on": None if lk is None else {"source": _source_str(lk[0]) or self.url,
                                                  "system_id": lk[1], "component_id": lk[2]},
            "rx_messages": st.rx_messages, "rx_signed": st.rx_signed, "rx_bad": st.rx_bad,
            "rejected": dict(st.rejected), "rejected_total": st.rejected_total,
            "rejected_by_type": dict(st.rejected_by_type), "rejected_first": list(st.rejected_first),
        }

    def silence_hint(self) -> str:
        """Why no vehicle was heard, when frames were dropped: '' if none were."""
        rej = self.stats.rejected
        if not rej:
            return ""
        kinds = ", ".join(f"{n} {k.replace('_', ' ')}" for k, n in sorted(rej.items()))
        if self.signing is not None and (rej.get("unsigned") or rej.get("bad_signature") or rej.get("replayed")):
            return (f" (dropped {kinds}: is the vehicle signing with key {self.signing.fingerprint}? "
                    "provision it with --signing-setup)")
        return f" (dropped {kinds})"

    # -- parsing -----------------------------------------------------------------------
    def _parser(self, source):
        p = self._parsers.get(source)
        if p is None:
            if len(self._parsers) > self._MAX_SOURCES:  # a flood of senders: forget the oldest stranger
                for k in list(self._parsers):
                    if k is not None and (self.locked is None or k != self.locked[0]):
                        del self._parsers[k]
                        break
            p = StreamParser(self._decoder, self.mav)
            self._parsers[source] = p
        return p

    def _parse(self, source, data: bytes) -> list:
        """``data`` from ``source`` through its parser: the messages; damage and frames the
        signing rules refuse go to the counters."""
        p = self._parser(source)
        bad = p.bad
        msgs = p.feed(data)
        st = self.stats
        st.rx_bad += p.bad - bad
        if p.rejected:
            for kind, sysid, compid, msg_id in p.rejected:
                st.note_rejected(kind, source, sysid, compid, _msg_name(msg_id))
            p.rejected.clear()
        return msgs

    def _read_parse(self) -> list[tuple[float, object]]:
        if self._closed:
            return []
        batches = []
        for source, data in self._t.read_from():
            msgs = self._parse(source, data)
            if msgs:
                batches.append((source, msgs))
        if not batches:
            return []
        t_rx = time.monotonic()
        t_wall = time.time()
        out = []
        add_peer = getattr(self._t, "add_peer", None)
        for source, msgs in batches:
            for m in msgs:
                lk = self.locked
                if lk is not None and ((source is not None and source != lk[0]) or m.get_srcSystem() != lk[1]
                                       or m.get_srcComponent() != lk[2]):
                    self.stats.note_rejected("other_source", source, m.get_srcSystem(), m.get_srcComponent(),
                                             m.get_type())
                    continue
                if m.get_signed():
                    self.stats.rx_signed += 1
                if add_peer is not None and source is not None:
                    add_peer(source)
                if self.tlog is not None:
                    self.tlog.write(m.get_msgbuf(), t_wall)
                self._on_message(m, t_rx, source)
                out.append((t_rx, m))
        return out

    def _on_message(self, m, t_rx: float, source=None) -> None:
        st = self.stats
        st.rx_messages += 1
        mtype = m.get_type()
        st.rx_by_type[mtype] = st.rx_by_type.get(mtype, 0) + 1
        if mtype == "HEARTBEAT" and is_vehicle_heartbeat(m):
            if self.target_system in (0, m.get_srcSystem()):
                if self.locked is None and self.lock_vehicle:
                    self.locked = (source, m.get_srcSystem(), m.get_srcComponent())
                    self._dest = source
                self.vehicle = vehicle_info_from_heartbeat(m, t_rx)
                self.target_system = m.get_srcSystem()
                self.target_component = m.get_srcComponent()
                self.last_heartbeat_rx_s = t_rx
        if self._waiters:
            for w in list(self._waiters):
                if w.msg is None and w.pred(m):
                    w.msg = m
                    self._waiters.remove(w)

    def recv_nonblocking(self) -> list[tuple[float, object]]:
        """Every message that has arrived, as (t_rx_s monotonic, msg). Never blocks."""
        self.service()
        new = self._read_parse()
        if self._backlog:
            out = list(self._backlog)
            self._backlog.clear()
            out.extend(new)
            return out
        return new

    def send(self, msg, t_wall_s: float | None = None) -> None:
        """Pack with our system/component id and the next sequence number, send, log.

        ``t_wall_s`` stamps the tlog record (default: now); the runtime passes its tick
        time so that replay reads back the exact time the tick computed with."""
        if self._closed:
            raise LinkError("send on a closed link")
        buf = self._pack(msg, self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        self._t.write(buf, self._dest)
        self.stats.tx_messages += 1
        if self.tlog is not None:
            self.tlog.write(buf, t_wall_s)

    def send_many(self, msgs, t_wall_s: float | None = None) -> None:
        """Send several messages with one write on stream transports (one syscall)."""
        if self._closed:
            raise LinkError("send on a closed link")
        if not msgs:
            return
        bufs = []
        for msg in msgs:
            bufs.append(self._pack(msg, self.mav))
            self.mav.seq = (self.mav.seq + 1) % 256
        if isinstance(self._t, (_UdpIn, _UdpOut)):
            for b in bufs:  # one packet per datagram, as MAVLink peers expect
                self._t.write(b, self._dest)
        else:
            self._t.write(b"".join(bufs), self._dest)
        self.stats.tx_messages += len(bufs)
        if self.tlog is not None:
            t = time.time() if t_wall_s is None else t_wall_s
            for b in bufs:
                self.tlog.write(b, t)

    def send_heartbeat(self) -> None:
        self.send(mavlink.MAVLink_heartbeat_message(
            self.heartbeat_type, self.heartbeat_autopilot, 0, 0, mavlink.MAV_STATE_ACTIVE, 3))
        self.stats.heartbeats_sent += 1

    def service(self, now: float | None = None) -> None:
        """Send our heartbeat if due and flush the tlog if due. Cheap; call it every tick."""
        if self._closed:
            return
        if now is None:
            now = time.monotonic()
        if self.heartbeat_hz > 0 and now >= self._next_heartbeat:
            self._next_heartbeat = now + 1.0 / self.heartbeat_hz
            self.send_heartbeat()
        if self.tlog is not None and self.tlog._buf and now - self.tlog._last_flush >= self.tlog._flush_interval_s:
            self.tlog.flush()

    def heartbeat_age_s(self, now: float | None = None) -> float:
        if self.last_heartbeat_rx_s is None:
            return math.inf
        return (time.monotonic() if now is None else now) - self.last_heartbeat_rx_s

    def close(self) -> None:
        """Close the socket and flush/close the tlog. Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._t.close()
        finally:
            if self.tlog is not None:
                self.tlog.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    # -- waiting ------------------------------------------------------------------------
    def _pump_into_backlog(self) -> None:
        self.service()
        for item in self._read_parse():
            if len(self._backlog) >= self._backlog_max:
                self._backlog.popleft()
                self.stats.backlog_dropped += 1
            self._backlog.append(item)

    def _select(self, timeout_s: float) -> None:
        fds = self._t.fds() if hasattr(self._t, "fds") else ([self._t.fileno()] if self._t.fileno() is not None else [])
        if not fds:
            time.sleep(min(timeout_s, 0.005))
            return
        try:
            select.select(fds, [], [], max(0.0, timeout_s))
        except (OSError, ValueError):
            time.sleep(min(timeout_s, 0.005))

    @contextmanager
    def _waiting(self, pred: Callable):
        """A _Waiter registered for the block (messages read meanwhile are offered to it)."""
        w = _Waiter(pred)
        self._waiters.append(w)
        try:
            yield w
        finally:
            if w in self._waiters:
                self._waiters.remove(w)

    def watch(self, pred: Callable):
        """``with link.watch(pred):`` offers every message read during the block to ``pred``
        (return False to keep watching): e.g. collect the STATUSTEXTs around a command."""
        return self._waiting(pred)

    def wait_for(self, pred: Callable, timeout_s: float):
        """Block until a message satisfying ``pred`` arrives (returned) or timeout (None).

        Only messages read from now on count: what already sits in the backlog arrived
        before the caller's request and would be a stale answer (an old PARAM_VALUE).
        """
        with self._waiting(pred) as w:
            deadline = time.monotonic() + timeout_s
            while w.msg is None:
                self._pump_into_backlog()
                if w.msg is not None:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    return None
                self._select(min(left, 0.05))
            return w.msg

    async def wait_for_async(self, pred: Callable, timeout_s: float, poll_s: float = 0.002):
        """``wait_for`` for use inside an event loop: polls without blocking it."""
        import asyncio  # here: a replay, which never waits, need not import the event loop

        with self._waiting(pred) as w:
            deadline = time.monotonic() + timeout_s
            while w.msg is None:
                # another task calling recv_nonblocking() also satisfies the waiter
                self._pump_into_backlog()
                if w.msg is not None:
                    break
                if time.monotonic() >= deadline:
                    return None
                await asyncio.sleep(poll_s)
            return w.msg

    # -- vehicle identity -----------------------------------------------------------------
    def wait_heartbeat(self, timeout_s: float = 10.0) -> VehicleInfo:
        """Block until an autopilot's HEARTBEAT arrives; raise LinkTimeout if none does.

        Our own heartbeat goes out meanwhile, so a vehicle listening on UDP learns where we are.
        A heartbeat received less than a second ago counts.
        """
        if self.vehicle is not None and self.heartbeat_age_s() < 1.0:
            return self.vehicle
        m = self.wait_for(lambda m: is_vehicle_heartbeat(m) and self.target_system in (0, m.get_srcSystem()),
                          timeout_s)
        if m is None:
            raise LinkTimeout(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s{self.silence_hint()}")
        return self.vehicle

    async def wait_heartbeat_async(self, timeout_s: float = 10.0) -> VehicleInfo:
        if self.vehicle is not None and self.heartbeat_age_s() < 1.0:
            return self.vehicle
        m = await self.wait_for_async(
            lambda m: is_vehicle_heartbeat(m) and self.target_system in (0, m.get_srcSystem()), timeout_s)
        if m is None:
            raise LinkTimeout(f"no vehicle heartbeat on {self.url} within {timeout_s:g} s{self.silence_hint()}")
        return self.vehicle

    # -- commands -------------------------------------------------------------------------
    def _command_msg(self, command: int, params: Iterable[float], confirmation: int):
        p = [float(v) for v in params]
        if len(p) > 7:
            raise ValueError("COMMAND_LONG takes at most 7 parameters")
        p += [0.0] * (7 - len(p))
        for i, v in enumerate(p):
            if not math.isfinite(v):
                raise ValueError(f"COMMAND_LONG param{i + 1} is not finite")
        return mavlink.MAVLink_command_long_message(self.target_system, self.target_component, int(command),
                                                    confirmation, *p)

    def _ack_pred(self, command: int):
        tsys = self.target_system

        def pred(m):
            return (m.get_type() == "COMMAND_ACK" and m.command == command
                    and (tsys == 0 or m.get_srcSystem() == tsys)
                    and m.result != mavlink.MAV_RESULT_IN_PROGRESS)

        return pred

    def command_long(self, command: int, params: Iterable[float] = (), timeout_s: float = 1.0,
                     retries: int = 3) -> CommandAck:
        """Send COMMAND_LONG and wait for its COMMAND_ACK, resending up to ``retries`` times."""
        params = list(params)
        for attempt in range(max(1, retries)):
            self.send(self._command_msg(command, params, attempt))
            m = self.wait_for(self._ack_pred(command), timeout_s)
            if m is not None:
                return CommandAck(command, int(m.result), attempt + 1)
        return CommandAck(command, None, max(1, retries))

    async def command_long_async(self, command: int, params: Iterable[float] = (), timeout_s: float = 1.0,
                                 retries: int = 3) -> CommandAck:
        params = list(params)
        for attempt in range(max(1, retries)):
            self.send(self._command_msg(command, params, attempt))
            m = await self.wait_for_async(self._ack_pred(command), timeout_s)
            if m is not None:
                return CommandAck(command, int(m.result), attempt + 1)
        return CommandAck(command, None, max(1, retries))

    @staticmethod
    def interval_us_for(hz: float) -> int:
        """MAV_CMD_SET_MESSAGE_INTERVAL param2: microseconds, -1 = stop (hz <= 0)."""
        hz = float(hz)
        if not math.isfinite(hz):
            raise ValueError(f"message rate must be finite, got {hz}")
        if hz <= 0:
            return -1
        return max(1, int(round(1.0e6 / hz)))

    def set_message_interval(self, msg_id: int, hz: float, timeout_s: float = 1.0, retries: int = 3) -> CommandAck:
        """Ask for ``msg_id`` at ``hz`` (<= 0 stops it). ArduPilot truncates to whole
        milliseconds and caps the rate at 0.8 x SCHED_LOOP_RATE while still answering
        ACCEPTED (GCS_Common.cpp, cap_message_interval): check the achieved rate."""
        return self.command_long(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                 (int(msg_id), self.interval_us_for(hz)), timeout_s, retries)

    async def set_message_interval_async(self, msg_id: int, hz: float, timeout_s: float = 1.0,
                                         retries: int = 3) -> CommandAck:
        return await self.command_long_async(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL,
                                             (int(msg_id), self.interval_us_for(hz)), timeout_s, retries)

    def set_mode(self, custom_mode: int, timeout_s: float = 1.0, retries: int = 3) -> CommandAck:
        """MAV_CMD_DO_SET_MODE with MAV_MODE_FLAG_CUSTOM_MODE_ENABLED (ArduPilot mode numbers)."""
        return self.command_long(mavlink.MAV_CMD_DO_SET_MODE,
                                 (mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, int(custom_mode)), timeout_s, retries)

    def arm(self, arm: bool = True, force: bool = False, timeout_s: float = 1.0, retries: int = 3) -> CommandAck:
        """MAV_CMD_COMPONENT_ARM_DISARM; ``force`` sends ArduPilot's magic 21196 (skip checks)."""
        return self.command_long(mavlink.MAV_CMD_COMPONENT_ARM_DISARM,
                                 (1.0 if arm else 0.0, 21196.0 if force else 0.0), timeout_s, retries)


def open_link(url: str, source_system: int = 255, source_component: int = MAV_COMP_ID_ONBOARD_COMPUTER,
              tlog_path: str | Path | None = None, heartbeat_hz: float = 1.0, connect_timeout_s: float = 10.0,
              **kw) -> Link:
    """Open a MAVLink 2 link from a MAVProxy-style connection string (see module docstring).

    ``source_system`` must be the vehicle's GCS system id (ArduPilot MAV_GCS_SYSID, formerly
    SYSID_MYGCS, default 255) for RC_CHANNELS_OVERRIDE to be accepted.
    """
    transport = _open_transport(url, connect_timeout_s)
    return Link(transport, url, source_system=source_system, source_component=source_component,
                tlog_path=tlog_path, heartbeat_hz=heartbeat_hz, **kw)
