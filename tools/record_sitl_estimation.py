#!/usr/bin/env python3
"""Record a short ArduCopter SITL flight for the estimator's accuracy test.

Starts the real ArduCopter SITL in a temporary directory (instance ``-I N``: MAVLink on TCP
5760 + 10 N), asks for the streams the complementary filter and its judge need, flies
GUIDED position targets with heading changes, lands, and writes a tlog (the MAVProxy format,
``sitl_ctl.replay.tlog.TlogWriter``) holding only those messages:

    RAW_IMU (IMU 0 and compass 0, SCALED_IMU's units in ArduPilot), SCALED_IMU2, GPS_RAW_INT,
    GLOBAL_POSITION_INT, LOCAL_POSITION_NED, ATTITUDE and ATTITUDE_QUATERNION (the EKF3's
    estimate), SIMSTATE (the simulator's truth), HEARTBEAT.

    nice -n 10 .venv/bin/python tools/record_sitl_estimation.py \\
        --sitl DIR/arducopter-sitl --instance 7 --out tests/data/arducopter_sitl_flight.tlog

The SITL is stopped (by its own PID) however the script ends.
"""
from __future__ import annotations

import argparse
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from pymavlink import mavutil

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sitl_ctl.replay.tlog import TlogWriter  # noqa: E402

HOME = "-35.363261,149.165230,584,353"  # ArduPilot's default SITL home (Canberra)

# message -> rate requested (Hz). ArduPilot caps intervals at 0.8 x SCHED_LOOP_RATE.
STREAMS = {
    "RAW_IMU": 200.0,
    "SCALED_IMU2": 50.0,
    "GPS_RAW_INT": 10.0,
    "GLOBAL_POSITION_INT": 10.0,
    "LOCAL_POSITION_NED": 10.0,
    "ATTITUDE": 50.0,
    "ATTITUDE_QUATERNION": 50.0,
    "SIMSTATE": 50.0,
}
KEEP = set(STREAMS) | {"HEARTBEAT"}
NOT_RECORDED = {"EKF_STATUS_REPORT": 2.0}  # only to know when the EKF is ready


class Flight:
    def __init__(self, conn, writer: TlogWriter):
        self.m = conn
        self.w = writer
        self.last = {}

    def pump(self, seconds: float, until=None):
        """Read (and record) messages for ``seconds`` or until ``until(msg)`` is true."""
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            msg = self.m.recv_match(blocking=True, timeout=0.05)
            if msg is None:
                continue
            mt = msg.get_type()
            if mt == "BAD_DATA":
                continue
            self.last[mt] = msg
            if mt in KEEP and self.w is not None:
                self.w.write_frame(int(time.time() * 1e6), msg.get_msgbuf())
            if mt == "STATUSTEXT":
                print("  SITL:", msg.text, file=sys.stderr)
            if until is not None and until(msg):
                return msg
        return None

    def command(self, cmd, *p, wait=3.0):
        self.m.mav.command_long_send(self.m.target_system, self.m.target_component, cmd, 0, *p)
        ack = self.pump(wait, lambda x: x.get_type() == "COMMAND_ACK" and x.command == cmd)
        return ack is not None and ack.result == 0

    def goto(self, n, e, d, yaw_deg, seconds):
        mask = 0b0000_1001_1111_1000  # position + yaw only
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            self.m.mav.set_position_target_local_ned_send(0, self.m.target_system, self.m.target_component,
                                                          mavutil.mavlink.MAV_FRAME_LOCAL_NED, mask, n, e, d,
                                                          0, 0, 0, 0, 0, 0, math.radians(yaw_deg), 0)
            self.pump(0.5)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sitl", required=True, type=Path, help="unpacked arducopter-sitl directory (bin/, params/)")
    ap.add_argument("--instance", type=int, default=7)
    ap.add_argument("--out", required=True, type=Path)
    ap.add_argument("--ground-s", type=float, default=6.0, help="recorded time on the ground before arming")
    args = ap.parse_args()

    run_dir = Path(tempfile.mkdtemp(prefix="sitl_rec_"))
    parm = args.sitl / "params"
    cmd = [str(args.sitl / "bin" / "arducopter"), "--model", "x", "--speedup", "1", "--home", HOME,
           "--defaults", f"{parm / 'copter.parm'},{parm / 'copter-X.parm'}", f"-I{args.instance}"]
    proc = subprocess.Popen(cmd, cwd=run_dir, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    print(f"SITL pid {proc.pid} in {run_dir}", file=sys.stderr)
    writer = None
    try:
        port = 5760 + 10 * args.instance
        conn = None
        for _ in range(60):
            try:
                conn = mavutil.mavlink_connection(f"tcp:127.0.0.1:{port}", source_system=255, autoreconnect=False)
                break
            except OSError:
                time.sleep(0.5)
        if conn is None:
            raise SystemExit("SITL did not open its port")
        conn.wait_heartbeat(timeout=30)
        f = Flight(conn, None)
        for name, hz in {**STREAMS, **NOT_RECORDED}.items():
            mid = getattr(mavutil.mavlink, f"MAVLINK_MSG_ID_{name}")
            f.command(mavutil.mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mid, 1e6 / hz, 0, 0, 0, 0, 0)
        # wait for the EKF to use GPS (a LOCAL_POSITION_NED stream) and a 3D fix
        t0 = time.monotonic()
        while time.monotonic() - t0 < 120:
            f.pump(1.0)
            g = f.last.get("GPS_RAW_INT")
            e = f.last.get("EKF_STATUS_REPORT")
            if g is not None and g.fix_type >= 3 and "LOCAL_POSITION_NED" in f.last and e is not None and e.flags & 0x10:
                break
        else:
            raise SystemExit("no GPS fix / EKF position in 120 s")
        f.pump(10.0)  # let the EKF settle on its GPS origin
        print(f"ready after {time.monotonic() - t0:.0f} s; recording", file=sys.stderr)
        writer = TlogWriter(args.out)
        f.w = writer
        f.pump(args.ground_s)
        f.m.set_mode("GUIDED")
        f.pump(1.0)
        for _ in range(20):
            if f.command(mavutil.mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1, 0, 0, 0, 0, 0, 0):
                break
            f.pump(1.0)
        else:
            raise SystemExit("could not arm")
        f.command(mavutil.mavlink.MAV_CMD_NAV_TAKEOFF, 0, 0, 0, 0, 0, 0, 5.0)
        f.pump(9.0)
        # position targets (NED from the EKF origin), with heading changes
        f.goto(12.0, 0.0, -5.0, 0.0, 8.0)
        f.goto(12.0, 12.0, -7.0, 90.0, 8.0)
        f.goto(0.0, 12.0, -5.0, 200.0, 8.0)
        f.goto(0.0, 0.0, -6.0, 300.0, 8.0)
        f.command(mavutil.mavlink.MAV_CMD_NAV_LAND, 0, 0, 0, 0, 0, 0, 0)
        f.pump(12.0, lambda x: x.get_type() == "HEARTBEAT" and x.get_srcSystem() == 1
               and not x.base_mode & mavutil.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
        f.pump(2.0)
        print(f"wrote {args.out} ({args.out.stat().st_size / 1e6:.2f} MB)", file=sys.stderr)
        return 0
    finally:
        if writer is not None:
            writer.close()
        try:
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(timeout=10)
        except (ProcessLookupError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGKILL)
        shutil.rmtree(run_dir, ignore_errors=True)


if __name__ == "__main__":
    sys.exit(main())
