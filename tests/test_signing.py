"""MAVLink 2 signing and the vehicle lock: keys as MAVProxy makes them, signed links both ways,
forged frames (unsigned, wrong key, replayed, from another address) dropped and counted, the
embedded vehicle's SETUP_SIGNING by ArduPilot's rules, and a hostile third process sending
the vehicle's own identity at a flying session."""
from __future__ import annotations

import asyncio
import hashlib
import json
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

from sitl_ctl.link.connection import mavlink as M
from sitl_ctl.link.connection import open_link
from sitl_ctl.link.signing import (ACCEPT_UNSIGNED_ARDUPILOT, KEY_LOAD_ADVANCE, Signing, key_from_options,
                                   load_key, passphrase_to_key, provision, setup_signing_message,
                                   signing_timestamp)

FORGER = Path(__file__).with_name("mavlink_forger.py")
KEY = passphrase_to_key("correct horse battery staple")
OTHER = passphrase_to_key("not the vehicle's")


@pytest.fixture(autouse=True)
def _bounded_wall_time():
    from _wall_limit import wall_limit

    with wall_limit(90):
        yield


def vehicle_heartbeat(armed=True):
    base = M.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | (M.MAV_MODE_FLAG_SAFETY_ARMED if armed else 0)
    return M.MAVLink_heartbeat_message(M.MAV_TYPE_QUADROTOR, M.MAV_AUTOPILOT_ARDUPILOTMEGA, base, 2, 4, 3)


def attitude(roll=0.0):
    return M.MAVLink_attitude_message(1000, roll, 0.0, 0.0, 0.0, 0.0, 0.0)


def drain(link, seconds, until=None):
    out = []
    t_end = time.monotonic() + seconds
    while time.monotonic() < t_end:
        out.extend(m for _t, m in link.recv_nonblocking())
        if until is not None and until(out):
            break
        time.sleep(0.002)
    return out


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --- keys ------------------------------------------------------------------------------------


def test_keys_as_mavproxy_and_files(tmp_path):
    assert passphrase_to_key("abc") == hashlib.sha256(b"abc").digest()  # MAVProxy: sha256(ascii)
    raw = tmp_path / "raw.key"
    raw.write_bytes(KEY)
    hexf = tmp_path / "hex.key"
    hexf.write_text(KEY.hex() + "\n")
    assert load_key(str(raw)) == load_key(str(hexf)) == load_key(KEY.hex()) == KEY
    assert key_from_options(None, "correct horse battery staple") == KEY and key_from_options(None, None) is None
    for bad, says in [("0" * 64, "all-zero"), ("abc", "neither a file"), (str(tmp_path), "not a file")]:
        with pytest.raises(ValueError, match=says):
            load_key(bad)
    (tmp_path / "short.key").write_bytes(b"\x01" * 31)
    with pytest.raises(ValueError, match="31 bytes"):
        load_key(str(tmp_path / "short.key"))
    with pytest.raises(ValueError, match="ASCII"):
        passphrase_to_key("pässword")
    with pytest.raises(ValueError, match="not both"):
        key_from_options(KEY.hex(), "x")
    assert KEY.hex() not in repr(Signing(KEY)) and Signing(KEY).fingerprint in repr(Signing(KEY))
    ts = signing_timestamp(1420070400 + 1.5)
    assert ts == 150_000  # 10 us units since 2015
    m = setup_signing_message(1, 1, KEY, ts)
    assert bytes(bytearray(m.secret_key)) == KEY and m.initial_timestamp == ts
    off = setup_signing_message(1, 1, None)
    assert not any(off.secret_key) and off.initial_timestamp == 0


# --- signed links ------------------------------------------------------------------------------


@pytest.fixture
def signed_pair():
    """(fake vehicle on UDP signing as ArduPilot, our signed link to it)."""
    veh = open_link("udpin:127.0.0.1:0", source_system=1, source_component=1, heartbeat_hz=0, lock_vehicle=False,
                    signing=Signing(KEY, accept_unsigned=ACCEPT_UNSIGNED_ARDUPILOT))
    ours = open_link(f"udpout:127.0.0.1:{veh.local_address[1]}", signing=Signing(KEY))
    yield veh, ours
    ours.close()
    veh.close()


def test_signed_both_ways_and_forgeries_dropped(signed_pair):
    veh, ours = signed_pair
    ours.service()  # our (signed) heartbeat: the vehicle learns where we are
    got = drain(veh, 2.0, until=lambda ms: any(m.get_type() == "HEARTBEAT" for m in ms))
    assert got and all(m.get_signed() for m in got)
    veh.send(vehicle_heartbeat())
    ours.wait_heartbeat(2.0)
    assert ours.locked[1:] == (1, 1) and ours.vehicle.armed
    port = ours.local_address[1]

    # a stranger on the same host, claiming the vehicle's identity: unsigned, then signed
    # with another key and a timestamp a day ahead, then a genuine frame replayed
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    unsigned = M.MAVLink(None, srcSystem=1, srcComponent=1)
    wrong = M.MAVLink(None, srcSystem=1, srcComponent=1)
    wrong.signing.secret_key, wrong.signing.sign_outgoing = OTHER, True
    wrong.signing.timestamp = signing_timestamp() + 86400 * 100_000
    for _ in range(5):
        stranger.sendto(attitude(1.0).pack(unsigned), ("127.0.0.1", port))
        stranger.sendto(attitude(1.0).pack(wrong), ("127.0.0.1", port))
    genuine = attitude(0.1).pack(veh.mav)
    veh._t.write(genuine)
    veh.send(attitude(0.2))
    time.sleep(0.05)
    stranger.sendto(genuine, ("127.0.0.1", port))  # a recorded frame, played back
    stranger.close()
    msgs = drain(ours, 0.5)
    rolls = [round(m.roll, 3) for m in msgs if m.get_type() == "ATTITUDE"]
    assert rolls == [0.1, 0.2], rolls  # only the vehicle's, each once
    rej = ours.stats.rejected
    assert rej.get("unsigned") == 5 and rej.get("bad_signature") == 5 and rej.get("replayed") == 1, rej
    s = ours.security_summary()
    assert s["rejected_total"] == 11 and s["rejected_by_type"] == {"ATTITUDE": 11} and s["rx_signed"] >= 3
    assert s["rejected_first"][0]["system_id"] == 1 and s["signing"]["key_id"] == Signing(KEY).fingerprint

    # a forged frame's far-future timestamp did not poison the vehicle's stream: it still gets through
    veh.send(attitude(0.3))
    assert [round(m.roll, 3) for m in drain(ours, 0.5) if m.get_type() == "ATTITUDE"] == [0.3]


def test_unsigned_peer_is_not_heard_by_a_signing_vehicle(signed_pair):
    veh, _ours = signed_pair
    with open_link(f"udpout:127.0.0.1:{veh.local_address[1]}") as plain:
        plain.service()  # its unsigned heartbeat
        assert drain(veh, 0.3) == [] and veh.stats.rejected == {"unsigned": 1}
        assert veh._t.peers == {}  # the vehicle's streams do not go to an unsigned stranger
        plain.send(M.MAVLink_radio_status_message(200, 190, 50, 40, 30, 0, 0))  # radios do not sign: taken
        msgs = drain(veh, 0.5, until=lambda ms: any(m.get_type() == "RADIO_STATUS" for m in ms))
    assert [m.get_type() for m in msgs] == ["RADIO_STATUS"] and veh.stats.rejected == {"unsigned": 1}


def test_without_signing_the_link_locks_onto_the_first_vehicle():
    """udpin: the vehicle's address, system and component id; a stranger who sends junk and
    then the vehicle's identity is neither believed nor sent to (issue: 6 bytes -> 302 datagrams)."""
    ours = open_link("udpin:127.0.0.1:0", heartbeat_hz=20.0)
    port = ours.local_address[1]
    stranger = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    stranger.bind(("127.0.0.1", 0))
    stranger.setblocking(False)
    try:
        stranger.sendto(b"hello!", ("127.0.0.1", port))  # 6 bytes, no MAVLink
        drain(ours, 0.2)
        with open_link(f"udpout:127.0.0.1:{port}", source_system=1, source_component=1, heartbeat_hz=0) as veh:
            veh.send(vehicle_heartbeat())
            ours.wait_heartbeat(2.0)
            assert ours.locked[1:] == (1, 1)
            spoof = M.MAVLink(None, srcSystem=1, srcComponent=1)
            other_comp = M.MAVLink(None, srcSystem=1, srcComponent=2)
            for _ in range(3):
                stranger.sendto(attitude(1.0).pack(spoof), ("127.0.0.1", port))
                stranger.sendto(vehicle_heartbeat(armed=False).pack(spoof), ("127.0.0.1", port))
                veh._t.write(attitude(0.5).pack(other_comp))  # the vehicle's address, another component
            veh.send(attitude(0.1))
            msgs = drain(ours, 0.5)
            got_at_vehicle = drain(veh, 0.2)
        assert [round(m.roll, 3) for m in msgs if m.get_type() == "ATTITUDE"] == [0.1]
        assert ours.vehicle.armed  # the stranger's "disarmed" heartbeat was not believed
        assert ours.stats.rejected == {"other_source": 9}, ours.stats.rejected
        assert any(m.get_type() == "HEARTBEAT" for m in got_at_vehicle)  # we talk to the vehicle
        n = 0
        while True:
            try:
                stranger.recvfrom(65535)
                n += 1
            except BlockingIOError:
                break
        assert n == 0, f"the stranger was sent {n} datagrams"
    finally:
        stranger.close()
        ours.close()


# --- the embedded vehicle's SETUP_SIGNING ------------------------------------------------------


def test_vehicle_setup_signing_rules():
    """GCS_Signing.cpp: refused while armed (with its STATUSTEXT), stored with the clock a
    minute past the given timestamp, an all-zero key with timestamp 0 turns signing off."""
    from sitl_ctl.sim.vehicle import VehicleConfig, VehicleSim

    sim = VehicleSim(VehicleConfig(start="air"))
    sim.handle(setup_signing_message(1, 1, KEY, 12345))
    out = sim.take_outbox()
    assert sim.signing_request is None and sim.stats["setup_signing_refused_armed"] == 1
    assert [m.get_type() for m in out] == ["STATUSTEXT"] and "Won't setup signing when armed" in out[0].text
    sim.armed = False
    sim.handle(setup_signing_message(2, 1, KEY, 12345))  # another system's: not ours
    assert sim.signing_request is None
    sim.handle(setup_signing_message(1, 1, KEY, 12345))
    assert sim.signing_request == (KEY, 12345 + KEY_LOAD_ADVANCE)
    sim.handle(setup_signing_message(1, 1, None))
    assert sim.signing_request == (None, 0)


def test_provision_the_embedded_vehicle_then_only_signed_peers_are_heard():
    """``provision`` (fly --signing-setup) on a disarmed embedded vehicle: SETUP_SIGNING, then
    its frames are signed with the key; an unsigned GCS gets no parameter, a signed one does."""
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start="ground"), mode="thread").start()
    try:
        r = provision(v.url, KEY, timeout_s=5.0)
        assert r["key_id"] == Signing(KEY).fingerprint and r["timestamp"] > signing_timestamp()
        read = M.MAVLink_param_request_read_message(1, 1, b"ANGLE_MAX", -1)
        with open_link(v.url) as plain:
            plain.send(read)
            assert plain.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 0.3) is None
        with open_link(v.url, signing=Signing(KEY, initial_timestamp=r["timestamp"] + 1)) as signed:
            signed.send(read)
            pv = signed.wait_for(lambda m: m.get_type() == "PARAM_VALUE", 2.0)
            assert pv is not None and pv.get_signed() and pv.param_value == 3000
        assert v.server.link.stats.rejected.get("unsigned", 0) >= 1
    finally:
        v.stop()


def test_provision_with_another_key_is_refused_with_the_reason():
    """Once it signs, the vehicle ignores a SETUP_SIGNING signed with another key (ArduPilot:
    only its current key, or SERIAL0): provision says so rather than flying unheard."""
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start="ground", signing_key=KEY),
                        mode="thread").start()
    try:
        with pytest.raises(ValueError, match="signed with another key"):
            provision(v.url, OTHER, timeout_s=1.5)  # 1 Hz heartbeat, then 3 x 0.5 s
        assert v.server.link.stats.rejected.get("bad_signature", 0) >= 3  # our three SETUP_SIGNINGs
        assert v.server.link.signing.key == KEY
    finally:
        v.stop()


def test_provision_refuses_an_armed_vehicle():
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    v = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start="air"), mode="thread").start()
    try:
        with pytest.raises(ValueError, match="armed"):
            provision(v.url, KEY, timeout_s=5.0)
    finally:
        v.stop()


# --- a hostile third process at a flying session -----------------------------------------------


def _forger(port: int, mode: str, duration_s: float, go_file: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, str(FORGER), "--to", f"127.0.0.1:{port}", "--sysid", "1",
                             "--compid", "1", "--mode", mode, "--duration", repr(duration_s), "--rate", "100",
                             "--go-file", str(go_file)],
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


@pytest.mark.slow
@pytest.mark.parametrize("signing, mode", [(True, "unsigned"), (True, "wrong-key"), (False, "unsigned")])
def test_forger_claiming_the_vehicle_is_ignored_by_a_flying_session(tmp_path, signing, mode):
    """The embedded vehicle sends to our UDP port (as PX4 to 14540); a third process sends
    forged HEARTBEAT/ATTITUDE/GLOBAL_POSITION_INT/RC_CHANNELS with the vehicle's system id to
    the same port from before the vehicle is up to after the session. The session flies its
    duration as if the forger were not there; every forged frame is dropped and counted in
    session.json; the forger is sent nothing."""
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    port = free_udp_port()
    url = f"udpin:127.0.0.1:{port}"
    go = tmp_path / "go"
    forger = _forger(port, mode, 5.0, go)
    v = EmbeddedVehicle(VehicleConfig(listen=f"udpout:127.0.0.1:{port}", lockstep=True, rate_hz=100.0,
                                      start_mode="ALT_HOLD", signing_key=KEY if signing else None),
                        mode="thread")
    try:
        time.sleep(0.3)
        v.start()
        assert v.url == url
        vehicle_source = f"127.0.0.1:{v.server.link.local_address[1]}"
        if signing:  # the forger is at the port before the session opens it: its heartbeat comes first
            go.touch()
            time.sleep(0.3)
        cfg = PipelineConfig(controller="two-step", trajectory="circle", time_base="lockstep")
        opts = SessionOptions(url=url, pipeline=cfg, log_dir=tmp_path / "log", engage_now=True, set_mode=True,
                              stream_check_s=0.5, duration_s=3.0, signing=Signing(KEY) if signing else None)
        session = Session(opts)

        async def run():
            task = asyncio.ensure_future(session.run())
            if not signing:  # without signing the first vehicle heard wins: the forger starts after the lock
                while session.link is None or session.link.locked is None:
                    await asyncio.sleep(0.005)
                go.touch()
            return await task

        res = asyncio.run(run())
        out, err = forger.communicate(timeout=15)
    finally:
        v.stop()
        if forger.poll() is None:
            forger.kill()
            forger.communicate()
    assert res.end_reason == "duration", res.detail
    assert res.tracking["rmse_position_m"] < 0.1 and res.tracking["max_tilt_deg"] < 20.0, res.tracking
    sent = json.loads(out.strip().splitlines()[-1])
    link = json.loads((tmp_path / "log" / "session.json").read_text())["link"]
    print(mode, "signing" if signing else "no signing", sent, link["rejected"])
    assert link["locked_on"] == {"source": vehicle_source, "system_id": 1, "component_id": 1}, link["locked_on"]
    kind = {"unsigned": "unsigned", "wrong-key": "bad_signature"}[mode] if signing else "other_source"
    assert link["rejected"].get(kind, 0) > 20 and set(link["rejected"]) == {kind}, link["rejected"]
    assert sent["received_datagrams"] == 0, sent
    if signing:
        assert link["rx_signed"] == link["rx_messages"] > 100


# --- the command line ----------------------------------------------------------------------------


@pytest.mark.parametrize("args, says", [
    (["--signing-key", "nothex"], "neither a file nor 64 hex digits"),
    (["--signing-key", "00" * 32], "all-zero"),
    (["--signing-passphrase", "pässword"], "ASCII"),
    (["--signing-passphrase", "a", "--signing-key", "11" * 32], "not both"),
    (["--signing-setup"], "needs the key"),
    (["--signing-setup", "--signing-passphrase", "a"], "provisions an autopilot (--connect)"),
])
def test_bad_signing_input_is_one_line_before_anything_starts(tmp_path, args, says):
    from click.testing import CliRunner

    from sitl_ctl.cli import main

    r = CliRunner().invoke(main, ["fly", "--log-dir", str(tmp_path / "log"), *args])
    assert r.exit_code == 2 and says in r.output and "Traceback" not in r.output, r.output
    assert not (tmp_path / "log" / "session.json").exists()


def test_the_summary_says_what_the_link_dropped(capsys):
    from sitl_ctl.runtime.cli import print_summary

    link = {"signing": {"key_id": "84c8b8eb"}, "rx_signed": 1284,
            "locked_on": {"source": "127.0.0.1:14550", "system_id": 1, "component_id": 1},
            "rejected": {"unsigned": 3, "other_source": 2}, "rejected_total": 5}
    d = {"controller": "two-step", "gains": None, "output": "angles", "trajectory": "hover", "end_reason": "duration",
         "ticks": 1, "rmse_position_m": None, "final_position_error_m": None, "max_position_error_m": None,
         "max_tilt_deg": None, "diverged": False, "loop": {}, "tlog": "", "controller_log": "", "link": link}
    print_summary(d)
    line = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("  link:")]
    assert line == ["  link: signed (key 84c8b8eb), 1284 signed frames in; locked on 127.0.0.1:14550 sysid 1 comp 1; "
                    "dropped 5: 2 other source, 3 unsigned"], line


def test_each_tcp_client_is_parsed_on_its_own():
    """Two GCS clients of one listening link (the embedded vehicle's tcpin), each sending half
    a frame, then the other half: both frames arrive whole (one shared parser would splice
    one client's bytes into the other's frame and lose both)."""
    srv = open_link("tcpin:127.0.0.1:0", source_system=1, source_component=1, heartbeat_hz=0, lock_vehicle=False)
    a, b = (socket.create_connection(("127.0.0.1", srv.local_address[1])) for _ in range(2))
    try:
        fa = M.MAVLink_named_value_int_message(0, b"A", 1).pack(M.MAVLink(None, srcSystem=255, srcComponent=1))
        fb = M.MAVLink_named_value_int_message(0, b"B", 2).pack(M.MAVLink(None, srcSystem=254, srcComponent=1))
        drain(srv, 0.1)  # both accepted
        a.sendall(fa[:7])
        b.sendall(fb[:9])
        drain(srv, 0.05)
        a.sendall(fa[7:])
        b.sendall(fb[9:])
        got = drain(srv, 0.5, until=lambda ms: len(ms) >= 2)
        assert sorted((m.get_srcSystem(), m.value) for m in got) == [(254, 2), (255, 1)]
        assert srv.stats.rx_bad == 0
    finally:
        a.close()
        b.close()
        srv.close()
