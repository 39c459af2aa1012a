"""Real MAVLink peers against our endpoints: MAVProxy and MAVSDK on the embedded vehicle,
and pymavlink / mavlogdump.py on the tlogs our link writes. Loopback, free ports, bounded."""
from __future__ import annotations

import asyncio
import os
import shutil
import signal
import struct
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import pytest

from sitl_ctl.link.connection import mavlink, open_link
from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

pytestmark = pytest.mark.integration

BIN = Path(sys.executable).parent


def _tool(name: str) -> str:
    path = BIN / name
    if path.exists():
        return str(path)
    found = shutil.which(name)
    assert found, f"{name} is not installed (it is a test dependency: pip install -e '.[test]')"
    return found


@pytest.fixture
def vehicle():
    ev = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", seed=1)).start(timeout_s=60)
    try:
        yield ev
    finally:
        ev.stop()


def _stop(proc: subprocess.Popen, timeout_s: float = 5.0) -> str:
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGTERM)
    try:
        out, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        out, _ = proc.communicate(timeout=timeout_s)
    return out or ""


# --- MAVProxy ------------------------------------------------------------------------------


def test_mavproxy_sees_heartbeat_mode_and_position(vehicle, tmp_path):
    """MAVProxy as the GCS (non-interactive): it finds the vehicle, reads its parameters,
    changes its mode with its own `mode` command, and forwards everything to our port."""
    listener = open_link("udpin:127.0.0.1:0", source_system=250, heartbeat_hz=0)
    port = listener.local_address[1]
    console_path = tmp_path / "mavproxy.out"
    console = console_path.open("w")
    proc = subprocess.Popen(
        [sys.executable, _tool("mavproxy.py"), f"--master={vehicle.url}", f"--out=udpout:127.0.0.1:{port}",
         "--non-interactive", f"--state-basedir={tmp_path}", f"--logfile={tmp_path / 'mavproxy.tlog'}",
         "--default-modules=mode,param,arm,output,misc,cmdlong", "--streamrate=10",
         "--cmd=repeat add 1 mode ALT_HOLD"],
        stdout=console, stderr=subprocess.STDOUT, text=True, start_new_session=True, cwd=tmp_path,
        env={**os.environ, "PYTHONUNBUFFERED": "1"})
    modes, pos = [], None
    try:
        deadline = time.monotonic() + 25.0
        while time.monotonic() < deadline and not (2 in modes and pos is not None):
            for _t, m in listener.recv_nonblocking():
                if m.get_srcSystem() != 1:
                    continue
                if m.get_type() == "HEARTBEAT":
                    modes.append(m.custom_mode)
                elif m.get_type() == "GLOBAL_POSITION_INT":
                    pos = m
            time.sleep(0.01)
        # let the parameter download finish before stopping it: MAVProxy prints
        # "Received N parameters" when it has them all (slow on a loaded machine)
        deadline = time.monotonic() + 30.0
        while time.monotonic() < deadline and "Received" not in console_path.read_text():
            time.sleep(0.2)
    finally:
        _stop(proc)
        console.close()
        listener.close()
    out = console_path.read_text()
    assert modes and modes[0] == 0, f"forwarded heartbeats: {modes}\n{out}"  # STABILIZE at start
    assert 2 in modes, f"MAVProxy's `mode ALT_HOLD` did not reach the vehicle: {modes}\n{out}"
    assert pos is not None, out
    assert abs(pos.relative_alt / 1000.0 - 10.0) < 1.5  # hovering at 10 m
    assert abs(pos.lat * 1e-7 - 48.42) < 1e-3 and abs(pos.lon * 1e-7 + 89.26) < 1e-3
    assert "Detected vehicle 1:1" in out and "Mode STABILIZE" in out and "ALT_HOLD" in out, out
    assert "ARMED" in out and "Received" in out and "parameters" in out, out
    # MAVProxy's own tlog, read back by pymavlink
    from pymavlink import mavutil

    mlog = mavutil.mavlink_connection(str(tmp_path / "mavproxy.tlog"))
    types = set()
    while (m := mlog.recv_match(blocking=False)) is not None:
        types.add(m.get_type())
    assert {"HEARTBEAT", "GLOBAL_POSITION_INT", "ATTITUDE"} <= types


# --- MAVSDK ----------------------------------------------------------------------------------


async def _first(gen, timeout_s=10.0):
    async def take():
        async for x in gen:
            return x

    return await asyncio.wait_for(take(), timeout_s)


async def _mavsdk_session(url: str):
    from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
    from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

    host, port = url.split(":")[1:]
    async with Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION)) as sdk:
        await sdk.add_any_connection(f"tcpout://{host}:{port}")
        system = await sdk.first_autopilot(timeout_s=15.0)
        assert system is not None, "MAVSDK found no autopilot"
        tel = TelemetryAsync(system)
        return {
            "sysid": await system.get_system_id(),
            "autopilot": await system.autopilot_type(),
            "position": await _first(tel.subscribe_position()),
            "attitude": await _first(tel.subscribe_attitude_euler()),
            "armed": await _first(tel.subscribe_armed()),
            "mode": await _first(tel.subscribe_flight_mode()),
        }


def test_mavsdk_reads_telemetry(vehicle):
    from mavsdk.autopilot import Autopilot
    from mavsdk.plugins.telemetry import FlightMode

    r = asyncio.run(asyncio.wait_for(_mavsdk_session(vehicle.url), 45.0))
    assert r["sysid"] == 1
    assert r["autopilot"] == Autopilot.ARDUPILOT
    p = r["position"]
    assert abs(p.relative_altitude_m - 10.0) < 1.5
    assert abs(p.latitude_deg - 48.42) < 1e-3 and abs(p.longitude_deg + 89.26) < 1e-3
    assert abs(r["attitude"].roll_deg) < 5 and abs(r["attitude"].pitch_deg) < 5
    assert r["armed"] is True
    assert r["mode"] == FlightMode.STABILIZED  # ArduCopter STABILIZE as MAVSDK names it


# --- tlog --------------------------------------------------------------------------------------


def _walk_tlog(path: Path) -> int:
    """Count records by the format itself (8-byte time + MAVLink packet); fail on a torn one."""
    data = path.read_bytes()
    i, n = 0, 0
    while i < len(data):
        assert i + 8 + 3 <= len(data), f"torn record at byte {i}"
        magic = data[i + 8]
        if magic == 0xFD:
            plen = data[i + 9]
            incompat = data[i + 10]
            size = 10 + plen + 2 + (13 if incompat & 1 else 0)  # header 10, CRC 2, signature 13
        else:
            assert magic == 0xFE, f"bad magic {magic:#x} at byte {i + 8}"
            size = 8 + data[i + 9]
        assert i + 8 + size <= len(data), f"torn record at byte {i}"
        (usec,) = struct.unpack(">Q", data[i:i + 8])
        assert abs(usec * 1e-6 - time.time()) < 3600
        i += 8 + size
        n += 1
    return n


def test_link_tlog_reads_back_in_pymavlink_and_mavlogdump(vehicle, tmp_path):
    from pymavlink import mavutil

    path = tmp_path / "flight.tlog"
    link = open_link(vehicle.url, tlog_path=path)
    try:
        link.wait_heartbeat(10.0)
        assert link.set_message_interval(mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50).accepted
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            link.recv_nonblocking()
            time.sleep(0.005)
        sent, received = link.stats.tx_messages, link.stats.rx_messages
    finally:
        link.close()
    assert _walk_tlog(path) == sent + received
    mlog = mavutil.mavlink_connection(str(path))
    by_src: dict[int, set] = {}
    last_t = 0.0
    n = 0
    while (m := mlog.recv_match(blocking=False)) is not None:
        by_src.setdefault(m.get_srcSystem(), set()).add(m.get_type())
        assert m._timestamp >= last_t - 1e-6  # tlog times in order
        last_t = m._timestamp
        n += 1
    assert n == sent + received
    assert {"HEARTBEAT", "COMMAND_LONG"} <= by_src[255]  # our traffic out
    assert {"HEARTBEAT", "COMMAND_ACK", "ATTITUDE_QUATERNION"} <= by_src[1]  # the vehicle's in
    out = subprocess.run([sys.executable, _tool("mavlogdump.py"), "--types", "ATTITUDE_QUATERNION", str(path)],
                         capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    lines = [ln for ln in out.stdout.splitlines() if "ATTITUDE_QUATERNION" in ln]
    assert len(lines) >= 40, out.stdout[-500:]  # ~50 Hz for 1 s


def test_tlog_survives_sigkill_on_a_record_boundary(tmp_path):
    """A process killed without any cleanup leaves a tlog of whole records (<= 0.2 s lost)."""
    path = tmp_path / "killed.tlog"
    script = textwrap.dedent(f"""
        import time
        from sitl_ctl.link.connection import open_link, mavlink
        link = open_link("udpout:127.0.0.1:9", tlog_path={str(path)!r}, heartbeat_hz=0)
        n = 0
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            link.send(mavlink.MAVLink_timesync_message(0, n))
            n += 1
            time.sleep(0.001)
        print("SENT", n, flush=True)
        time.sleep(30)
    """)
    proc = subprocess.Popen([sys.executable, "-c", script], stdout=subprocess.PIPE, text=True)
    try:
        line = proc.stdout.readline()
        assert line.startswith("SENT"), line
        n_sent = int(line.split()[1])
        proc.send_signal(signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
        proc.stdout.close()
    n_file = _walk_tlog(path)
    assert n_sent * 0.7 <= n_file <= n_sent  # everything but the last flush interval
    out = subprocess.run([sys.executable, _tool("mavlogdump.py"), str(path)], capture_output=True, text=True,
                         timeout=60)
    assert out.returncode == 0 and out.stdout.count("TIMESYNC") == n_file
