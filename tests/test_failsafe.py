"""One controller per vehicle: a second party overriding the channels we drive is seen in the
vehicle's RC_CHANNELS and releases control (unit rules, then a real second sender)."""
from __future__ import annotations

import asyncio
import threading
import time

import pytest

from sitl_ctl.runtime.failsafe import ForeignOverrideWatch


def _rc(r, p, t, y):
    return (r, p, t, y) + (1500,) * 14


def test_a_sender_there_before_us_is_caught_after_the_grace_reports():
    w = ForeignOverrideWatch(grace_reports=4)
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])
    said = [w.seen(_rc(1900, 1490, 1500, 1500)) for _ in range(7)]
    assert said[:6] == [None] * 6 and said[6] is not None  # 4 to arm, then 3 of the last 5


def test_quiet_until_our_values_show_then_three_strikes():
    w = ForeignOverrideWatch()
    assert w.seen(_rc(1500, 1500, 1500, 1500)) is None  # nothing sent yet
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])  # ch3 released: not watched
    assert w.channels == (1, 2, 4)
    assert w.seen(_rc(1500, 1500, 1200, 1500)) is None  # the pilot's sticks before ours apply: not armed
    assert w.seen(_rc(1510, 1490, 1200, 1500)) is None  # ours: armed
    for _ in range(2):
        assert w.seen(_rc(1995, 1490, 1200, 1500)) is None
    why = w.seen(_rc(1995, 1490, 1200, 1500))
    assert why is not None and "RC1" in why and "1995" in why and "1510-1510" in why


def test_a_single_odd_report_is_forgiven_and_recent_commands_count():
    w = ForeignOverrideWatch()
    for v in range(1500, 1530):
        w.sent([v, 1500, 0, 1500, 0, 0, 0, 0])
        assert w.seen(_rc(v - 3, 1500, 1500, 1500)) is None  # a report a few ticks behind ours
    assert w.seen(_rc(1700, 1500, 1500, 1500)) is None
    for _ in range(4):
        assert w.seen(_rc(1529, 1500, 1500, 1500)) is None  # ours again: the odd one ages out
    assert w.seen(_rc(1700, 1500, 1500, 1500)) is None


def test_two_senders_taking_turns_in_the_reports_are_caught():
    w = ForeignOverrideWatch()
    w.sent([1510, 1490, 0, 1500, 0, 0, 0, 0])
    assert w.seen(_rc(1510, 1490, 1500, 1500)) is None  # armed
    said = [w.seen(_rc(1900 if k % 2 == 0 else 1510, 1490, 1500, 1500)) for k in range(6)]
    assert said[:4] == [None] * 4 and said[4] is not None and "RC1" in said[4]


@pytest.mark.integration
def test_a_second_sender_on_our_channels_ends_the_session(tmp_path):
    from sitl_ctl.link.connection import mavlink, open_link
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import EndReason, Session, SessionOptions
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="tcpin:127.0.0.1:0", start_mode="ALT_HOLD"), mode="thread").start()
    stop = threading.Event()

    def intruder():  # another companion with the GCS system id, pushing roll right (before or
        time.sleep(3.0)  # after we engage, whichever comes first on this machine)
        with open_link(veh.url, source_system=255, source_component=191) as link:
            while not stop.is_set():
                link.send(mavlink.MAVLink_rc_channels_override_message(1, 1, 1900, 0, 0, 0, 0, 0, 0, 0))
                time.sleep(0.005)

    th = threading.Thread(target=intruder, daemon=True)
    th.start()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="wall")
        opts = SessionOptions(url=veh.url, pipeline=cfg, log_dir=tmp_path / "log", engage_now=True, set_mode=True,
                              duration_s=15.0, stream_check_s=0.5)
        res = asyncio.run(Session(opts).run())
    finally:
        stop.set()
        th.join(5)
        veh.stop()
    assert res.end_reason == EndReason.FOREIGN_CONTROL.value, res.detail
    assert "another party overrides RC1" in res.detail and "1900 us" in res.detail
