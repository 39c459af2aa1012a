"""A hostile third process: sends forged vehicle messages over UDP, as a stranger on the
network would, and counts what it gets back.

    python tests/mavlink_forger.py --to 127.0.0.1:14540 --sysid 1 --compid 1 \
        --mode unsigned|wrong-key --duration 3 --rate 50 [--go-file PATH]

It claims the vehicle's identity (HEARTBEAT as an armed ArduCopter, ATTITUDE rolled 60 deg,
GLOBAL_POSITION_INT 1 km away, RC_CHANNELS with every stick and the engage switch at an
extreme) from its own UDP port. ``wrong-key`` signs every frame with a key that is not the
vehicle's and a timestamp a day ahead (a frame that would poison a receiver recording a
stream's timestamp before checking its signature). Prints one JSON line at the end:
``{"sent": N, "received_datagrams": M, "received_bytes": B}``.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import math
import os
import socket
import sys
import time

os.environ["MAVLINK20"] = "1"
from pymavlink.dialects.v20 import ardupilotmega as M  # noqa: E402


def forged(t_s: float) -> list:
    ms = int(t_s * 1000) & 0xFFFFFFFF
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | M.MAV_MODE_FLAG_SAFETY_ARMED
    return [
        M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 2, 4, 3),
        M.MAVLink_attitude_message(ms, math.radians(60.0), 0.0, 0.0, 0.0, 0.0, 0.0),
        M.MAVLink_global_position_int_message(ms, -353000000, 1491000000, 600000, 20000, 0, 0, 0, 0),
        M.MAVLink_rc_channels_message(ms, 8, 2000, 2000, 2000, 2000, 1000, 1000, 1000, 1000,
                                      *([65535] * 10), 255),
    ]


def main(argv=None) -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--to", required=True, help="HOST:PORT of the UDP listener to forge to")
    ap.add_argument("--sysid", type=int, default=1)
    ap.add_argument("--compid", type=int, default=1)
    ap.add_argument("--mode", choices=["unsigned", "wrong-key"], default="unsigned")
    ap.add_argument("--duration", type=float, default=3.0)
    ap.add_argument("--rate", type=float, default=50.0, help="forged batches per second")
    ap.add_argument("--go-file", default=None, help="wait until this file exists before forging")
    a = ap.parse_args(argv)
    if a.go_file:
        t_end = time.monotonic() + 30.0
        while not os.path.exists(a.go_file) and time.monotonic() < t_end:
            time.sleep(0.005)
    host, port = a.to.rsplit(":", 1)
    dest = (host, int(port))
    mav = M.MAVLink(None, srcSystem=a.sysid, srcComponent=a.compid)
    if a.mode == "wrong-key":
        mav.signing.secret_key = hashlib.sha256(b"not the vehicle's key").digest()
        mav.signing.sign_outgoing = True
        mav.signing.link_id = 0
        mav.signing.timestamp = int((time.time() - 1420070400 + 86400) * 1e5)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setblocking(False)
    sent = got = got_bytes = 0
    t0 = time.monotonic()
    next_t = t0
    while time.monotonic() - t0 < a.duration:
        now = time.monotonic()
        if now >= next_t:
            next_t = now + 1.0 / a.rate
            for m in forged(now - t0):
                try:
                    sock.sendto(m.pack(mav), dest)
                    sent += 1
                except OSError:
                    pass
        try:
            while True:
                data, _addr = sock.recvfrom(65535)
                got += 1
                got_bytes += len(data)
        except (BlockingIOError, InterruptedError):
            pass
        except OSError:
            pass
        time.sleep(0.002)
    print(json.dumps({"sent": sent, "received_datagrams": got, "received_bytes": got_bytes}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
