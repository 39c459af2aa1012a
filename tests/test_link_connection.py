"""The link itself: connection strings, never blocking, heartbeat, waits that lose nothing,
retries, the parameter client, the tlog's flush cadence."""
from __future__ import annotations

import asyncio
import math
import struct
import time

import pytest

from sitl_ctl.link.connection import LinkError, LinkTimeout, is_vehicle_heartbeat, mavlink, open_link, parse_url
from sitl_ctl.link.params import ParamClient, decode_param_value, encode_param_value

M = mavlink


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    """Every test here talks to a vehicle: a hung one fails after 60 s (tests/_wall_limit.py)."""
    from _wall_limit import wall_limit

    with wall_limit(60):
        yield


def vehicle_heartbeat(custom_mode=0, armed=False):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, custom_mode, 4, 3)


@pytest.fixture
def pair():
    """(fake vehicle listening on UDP, our link to it)."""
    fake = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1, heartbeat_hz=0)
    ours = open_link(f"udpout:127.0.0.1:{fake.local_address[1]}")
    yield fake, ours
    ours.close()
    fake.close()


def drain(link, seconds):
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        out.extend(m for _t, m in link.recv_nonblocking())
        time.sleep(0.002)
    return out


# --- connection strings --------------------------------------------------------------------


@pytest.mark.parametrize("url,expected", [
    ("udpin:0.0.0.0:14550", ("udpin", ("0.0.0.0", 14550))),
    ("udp:0.0.0.0:14550", ("udpin", ("0.0.0.0", 14550))),
    ("udpout:192.168.1.5:14550", ("udpout", ("192.168.1.5", 14550))),
    ("tcp:127.0.0.1:5760", ("tcp", ("127.0.0.1", 5760))),
    ("tcpin:0.0.0.0:5760", ("tcpin", ("0.0.0.0", 5760))),
    ("/dev/ttyACM0,921600", ("serial", ("/dev/ttyACM0", 921600))),
    ("/dev/ttyUSB0", ("serial", ("/dev/ttyUSB0", 115200))),
    ("COM3,57600", ("serial", ("COM3", 57600))),
])
def test_mavproxy_style_urls(url, expected):
    assert parse_url(url) == expected


@pytest.mark.parametrize("url", ["", "   ", "udpin:14550", "tcp:host:port", "udpout:h:70000", "foo:1:2",
                                 "/dev/ttyACM0,fast", "/dev/ttyACM0,-5"])
def test_bad_urls_are_clear_errors(url):
    with pytest.raises(LinkError):
        parse_url(url)


def test_bad_ids_and_refused_tcp():
    with pytest.raises(LinkError):
        open_link("udpout:127.0.0.1:9", source_system=0)
    t0 = time.monotonic()
    with pytest.raises(LinkError, match="cannot connect"):
        open_link("tcp:127.0.0.1:1", connect_timeout_s=0.3)
    assert time.monotonic() - t0 < 10.0  # bounded by the timeout, not the OS's minutes
    with pytest.raises(LinkError):
        open_link("/dev/does-not-exist,57600")


# --- I/O -----------------------------------------------------------------------------------


def test_recv_never_blocks(pair):
    _fake, ours = pair
    t0 = time.perf_counter()
    for _ in range(100):
        assert ours.recv_nonblocking() == []  # nothing sent to us: nothing, at once
    assert time.perf_counter() - t0 < 5.0  # 100 calls: a blocking read would wait for ever


def test_our_heartbeat_is_an_onboard_controller_at_1_hz(pair):
    fake, ours = pair
    got, times = [], []
    t_end = time.monotonic() + 2.5
    while time.monotonic() < t_end:
        ours.recv_nonblocking()  # services our heartbeat
        for t, m in fake.recv_nonblocking():
            if m.get_type() == "HEARTBEAT":
                got.append(m)
                times.append(t)
        time.sleep(0.005)
    assert len(got) == 3  # t = 0, 1, 2 s
    assert all(0.85 < d < 1.35 for d in (times[1] - times[0], times[2] - times[1]))  # 1 Hz, not a burst
    hb = got[0]
    assert (hb.type, hb.autopilot) == (M.MAV_TYPE_ONBOARD_CONTROLLER, M.MAV_AUTOPILOT_INVALID)
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (255, 191)
    assert not is_vehicle_heartbeat(hb)


def test_wait_heartbeat_reports_the_vehicle_and_times_out(pair):
    fake, ours = pair
    with pytest.raises(LinkTimeout):
        ours.wait_heartbeat(0.3)
    drain(fake, 0.05)  # the fake learns our address from our heartbeat
    fake.send(vehicle_heartbeat(custom_mode=20, armed=True))
    info = ours.wait_heartbeat(1.0)
    assert info.autopilot == "ardupilot" and info.mode_name == "GUIDED_NOGPS" and info.armed
    assert ours.target_system == 1 and ours.target_component == 1 and ours.heartbeat_age_s() < 1.0


def test_waiting_loses_no_message(pair):
    fake, ours = pair
    ours.service()
    drain(fake, 0.05)
    for k in range(5):
        fake.send(M.MAVLink_system_time_message(k, k))
    fake.send(vehicle_heartbeat())
    assert ours.wait_for(lambda m: m.get_type() == "HEARTBEAT", 1.0) is not None
    got = [m for _t, m in ours.recv_nonblocking()]
    assert [m.time_boot_ms for m in got if m.get_type() == "SYSTEM_TIME"] == [0, 1, 2, 3, 4]
    assert any(m.get_type() == "HEARTBEAT" for m in got)  # the awaited one is handed out too


def test_command_retries_until_acked_and_reports_no_ack(pair):
    fake, ours = pair
    ours.service()
    drain(fake, 0.05)
    fake.send(vehicle_heartbeat())
    ours.wait_heartbeat(1.0)
    ack = ours.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, (31, 10000), timeout_s=0.15, retries=3)
    assert ack.result is None and ack.attempts == 3 and ack.result_name == "NO_ACK"
    cmds = [m for m in drain(fake, 0.05) if m.get_type() == "COMMAND_LONG"]
    assert [c.confirmation for c in cmds] == [0, 1, 2] and cmds[0].param2 == 10000 and cmds[0].target_system == 1
    with pytest.raises(ValueError):
        ours.command_long(M.MAV_CMD_SET_MESSAGE_INTERVAL, (31, math.nan))


def test_async_helpers_against_the_embedded_vehicle():
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    async def session(url):
        link = open_link(url)
        try:
            info = await link.wait_heartbeat_async(5.0)
            ack = await link.set_message_interval_async(M.MAVLINK_MSG_ID_ATTITUDE_QUATERNION, 50)
            value = await ParamClient(link).read_async("ANGLE_MAX")
            missing = await ParamClient(link).read_async("NOPE", timeout_s=0.1, retries=2)
            att = await link.wait_for_async(lambda m: m.get_type() == "ATTITUDE_QUATERNION", 2.0)
            return info, ack, value, missing, att
        finally:
            link.close()

    with EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0"), mode="thread") as ev:
        info, ack, value, missing, att = asyncio.run(session(ev.url))
    assert info.is_ardupilot and ack.accepted and value == 3000.0 and missing is None and att is not None


def test_read_many_pipelined_equals_one_by_one():
    """More names than the window, one the vehicle lacks: the same values as reading them one
    by one, the missing one None."""
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    names = ["ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "NOPE", "RCMAP_ROLL",
             "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW", "RC1_MIN", "RC1_MAX", "RC1_TRIM", "RC3_MIN", "RC3_MAX"]

    async def session(url):
        link = open_link(url, connect_timeout_s=5.0)
        try:
            await link.wait_heartbeat_async(5.0)
            many = await ParamClient(link).read_many_async(names, timeout_s=0.1, retries=2, window=4)
            one = {n: await ParamClient(link).read_async(n, timeout_s=0.1, retries=2) for n in names}
            return many, one
        finally:
            link.close()

    with EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0"), mode="thread") as ev:
        many, one = asyncio.run(session(ev.url))
    assert list(many) == names and many == one
    assert many["NOPE"] is None and many["ANGLE_MAX"] == 3000.0
    assert sum(v is not None for v in many.values()) == len(names) - 1


def test_px4_params_are_bytewise():
    as_float = struct.unpack("<f", struct.pack("<i", 123456))[0]
    assert decode_param_value(as_float, M.MAV_PARAM_TYPE_INT32, bytewise=True) == 123456
    assert decode_param_value(3000.0, M.MAV_PARAM_TYPE_INT16, bytewise=False) == 3000.0  # ArduPilot: C cast
    assert decode_param_value(0.25, M.MAV_PARAM_TYPE_REAL32, bytewise=True) == 0.25
    for t, v in ((M.MAV_PARAM_TYPE_INT32, -7), (M.MAV_PARAM_TYPE_UINT8, 200), (M.MAV_PARAM_TYPE_INT16, -300)):
        assert decode_param_value(encode_param_value(v, t, True), t, True) == v
    assert encode_param_value(5, M.MAV_PARAM_TYPE_INT32, True) != 5.0  # PX4: the bits of 5, not 5.0


def test_close_is_idempotent_and_send_after_close_fails(pair, tmp_path):
    _fake, ours = pair
    ours.close()
    ours.close()
    with pytest.raises(LinkError):
        ours.send(vehicle_heartbeat())
    assert ours.recv_nonblocking() == []


def test_tlog_is_flushed_while_running(pair, tmp_path):
    fake, _ = pair
    path = tmp_path / "x.tlog"
    link = open_link(f"udpout:127.0.0.1:{fake.local_address[1]}", tlog_path=path, heartbeat_hz=0)
    try:
        link.send(vehicle_heartbeat())
        assert path.stat().st_size == 0  # buffered...
        time.sleep(0.25)
        link.service()  # ...and written within the flush interval by the loop's own calls
        size = path.stat().st_size
        assert size == 8 + len(vehicle_heartbeat().pack(M.MAVLink(None)))
    finally:
        link.close()
