"""pytest fixtures: the real ArduCopter SITL, started from ``SITL_CTL_ARDUCOPTER=DIR``.

DIR holds ``bin/arducopter`` and ``params/copter.parm`` + ``params/copter-X.parm`` (an
ArduPilot ``./waf copter`` build's ``build/sitl/bin`` with ``Tools/autotest/default_params``
copied beside it). Without the variable every test that asks for these fixtures is skipped
with a one-line reason.

Each instance runs in its own temporary directory (SITL writes eeprom.bin, logs/, terrain/
there) and its own port block ``-I N`` (TCP 5760/5762/5763 + 10 N, UDP 5501 + 10 N for RC
in): N is the first block whose ports bind and whose lock file (an flock, held for the
instance's life) no other run holds, so parallel runs never share one. It is stopped by its
PID (SIGTERM, then SIGKILL) when the fixture ends, whatever ended it; PR_SET_PDEATHSIG takes
it down with the test process if that is killed outright.

Roles, as on a real field: the *pilot* (a GCS, system id 255 = MAV_GCS_SYSID, on SERIAL0 =
TCP 5760, which also starts the simulation) arms, takes off, holds the throttle with an RC3
override, can flip the engage switch (RC7) with an RC7 override, and watches what the
vehicle reports (RC_CHANNELS, HEARTBEAT, GLOBAL_POSITION_INT). ``sitl-ctl`` connects to
SERIAL1 (TCP 5762). ArduPilot takes RC_CHANNELS_OVERRIDE from any link whose sender has
system id MAV_GCS_SYSID, per channel: the pilot's RC3/RC7 and sitl-ctl's RC1/2/4 coexist.

Time: boot (EKF alignment, GPS checks: ~40 s of vehicle time) and the pilot's takeoff run
at ``--speedup`` (SIM_SPEEDUP); before ``sitl-ctl`` flies, SIM_SPEEDUP goes back to 1,
because the session's clocks are the wall clock.
"""
from __future__ import annotations

import asyncio
import contextlib
import ctypes
import fcntl
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ENV = "SITL_CTL_ARDUCOPTER"
HOME = "-35.363261,149.165230,584,353"  # ArduPilot's autotest home (CMAC, Canberra)
BOOT_SPEEDUP = 10.0
REPO = Path(__file__).resolve().parents[1]
_PR_SET_PDEATHSIG = 1


def arducopter_dir() -> Path | None:
    d = os.environ.get(ENV)
    return Path(d) if d else None


def _die_with_parent() -> None:  # in the child, before exec
    try:
        ctypes.CDLL("libc.so.6", use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except OSError:
        pass


def _ports(n: int) -> tuple[list[int], list[int]]:
    b = 10 * n
    return [5760 + b, 5762 + b, 5763 + b], [5501 + b]


def _bindable(tcp: list[int], udp: list[int]) -> bool:
    for kind, ports in ((socket.SOCK_STREAM, tcp), (socket.SOCK_DGRAM, udp)):
        for p in ports:
            with socket.socket(socket.AF_INET, kind) as s:
                try:
                    s.bind(("0.0.0.0", p))
                except OSError:
                    return False
    return True


def claim_instance(first: int = 1, last: int = 400):
    """(N, lock fd) for a free port block; the lock is held until the fd is closed."""
    for n in range(first, last + 1):
        fd = os.open(os.path.join(tempfile.gettempdir(), f"sitl_ctl-arducopter-I{n}.lock"), os.O_CREAT | os.O_RDWR)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            continue
        if _bindable(*_ports(n)):
            return n, fd
        os.close(fd)
    raise RuntimeError(f"no free ArduCopter SITL port block in -I {first}..{last}")


@dataclass
class ArduCopterSitl:
    """One running ``arducopter`` process."""

    proc: subprocess.Popen
    instance: int
    workdir: Path
    lock_fd: int
    log: object = None

    @property
    def pilot_url(self) -> str:
        return f"tcp:127.0.0.1:{5760 + 10 * self.instance}"

    @property
    def ctl_url(self) -> str:
        return f"tcp:127.0.0.1:{5762 + 10 * self.instance}"

    def pause(self) -> None:
        os.kill(self.proc.pid, signal.SIGSTOP)

    def resume(self) -> None:
        os.kill(self.proc.pid, signal.SIGCONT)

    def stop(self) -> None:
        """SIGCONT (a paused SITL ignores SIGTERM until resumed), SIGTERM, SIGKILL after 5 s."""
        p = self.proc
        if p.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(p.pid, signal.SIGCONT)
                os.kill(p.pid, signal.SIGTERM)
            try:
                p.wait(5.0)
            except subprocess.TimeoutExpired:
                with contextlib.suppress(ProcessLookupError):
                    os.kill(p.pid, signal.SIGKILL)
                p.wait(5.0)
        if self.log is not None:
            self.log.close()
            self.log = None
        if self.lock_fd >= 0:
            os.close(self.lock_fd)
            self.lock_fd = -1


def start_arducopter(root: Path, workdir: Path, speedup: float = BOOT_SPEEDUP) -> ArduCopterSitl:
    exe, parm = root / "bin" / "arducopter", root / "params"
    if not os.access(exe, os.X_OK):
        raise FileNotFoundError(f"{ENV}={root}: no executable bin/arducopter")
    defaults = f"{parm / 'copter.parm'},{parm / 'copter-X.parm'}"
    n, fd = claim_instance()
    workdir.mkdir(parents=True, exist_ok=True)
    log = open(workdir / "arducopter.out", "w")
    proc = subprocess.Popen([str(exe), "--model", "x", "--speedup", f"{speedup:g}", "--home", HOME,
                             "--defaults", defaults, "-I", str(n)],
                            cwd=workdir, stdout=log, stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL,
                            preexec_fn=_die_with_parent)
    return ArduCopterSitl(proc, n, workdir, fd, log)


# ---------------------------------------------------------------------------------------
# The pilot / GCS
# ---------------------------------------------------------------------------------------


@dataclass
class Seen:
    rc: list = field(default_factory=list)  # (t_monotonic, chan1..16 raw)
    servo: list = field(default_factory=list)  # (t_monotonic, SERVO_OUTPUT_RAW servo1..4 raw)
    hb: list = field(default_factory=list)  # (t_monotonic, custom_mode, armed)
    alt: list = field(default_factory=list)  # (t_monotonic, GLOBAL_POSITION_INT.relative_alt m)
    texts: list = field(default_factory=list)  # (t_monotonic, STATUSTEXT)


class Pilot:
    """A GCS on SERIAL0 in a thread: keeps its RC overrides alive (10 Hz, well inside
    RC_OVERRIDE_TIME) and records what the vehicle reports. ``throttle_us`` / ``engage_us``
    None leave RC3 / RC7 to the (simulated) radio."""

    def __init__(self, url: str):
        from sitl_ctl.link.connection import mavlink, open_link

        self.mavlink = mavlink
        self.link = open_link(url, source_system=255, source_component=mavlink.MAV_COMP_ID_MISSIONPLANNER,
                              heartbeat_type=mavlink.MAV_TYPE_GCS, heartbeat_autopilot=mavlink.MAV_AUTOPILOT_INVALID,
                              connect_timeout_s=20.0)
        self.throttle_us: int | None = None
        self.engage_us: int | None = None
        self.seen = Seen()
        self._lock = threading.RLock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    # -- setup (before the thread runs, or under its lock) ---------------------------------
    def run(self, coro_fn, *args, **kw):
        """Run ``coro_fn(link, ...)`` (sitl_ctl.link.ardupilot_flight) on the pilot's link."""
        with self._lock:
            return asyncio.run(coro_fn(self.link, *args, **kw))

    def set_param(self, name: str, value: float) -> None:
        from sitl_ctl.link.params import ParamClient

        with self._lock:
            got = ParamClient(self.link).set(name, value)
        if got is None or abs(got - value) > 1e-3 * max(1.0, abs(value)):
            raise RuntimeError(f"SITL did not take {name} = {value} (echo {got})")

    def read_param(self, name: str) -> float | None:
        from sitl_ctl.link.params import ParamClient

        with self._lock:
            return ParamClient(self.link).read(name)

    def set_mode(self, mode: str) -> None:
        from sitl_ctl.link.ardupilot_flight import set_mode

        if not self.run(set_mode, mode):
            raise RuntimeError(f"SITL did not switch to {mode} ({self.link.vehicle.describe()})")

    # -- the thread ------------------------------------------------------------------------
    def start(self) -> "Pilot":
        m = self.mavlink
        with self._lock:
            for mid, hz in ((m.MAVLINK_MSG_ID_RC_CHANNELS, 10.0), (m.MAVLINK_MSG_ID_GLOBAL_POSITION_INT, 10.0),
                            (m.MAVLINK_MSG_ID_SERVO_OUTPUT_RAW, 10.0)):
                self.link.set_message_interval(mid, hz)
        self._thread = threading.Thread(target=self._loop, name="sitl-pilot", daemon=True)
        self._thread.start()
        return self

    def _override(self):
        from sitl_ctl.link.ardupilot import RC_IGNORE, RC_IGNORE_HIGH

        ch = [RC_IGNORE] * 8 + [RC_IGNORE_HIGH] * 10  # leave every channel we do not hold alone
        if self.throttle_us is not None:
            ch[2] = int(self.throttle_us)
        if self.engage_us is not None:
            ch[6] = int(self.engage_us)
        v = self.link.vehicle
        return self.mavlink.MAVLink_rc_channels_override_message(v.system_id, v.component_id, *ch)

    def _loop(self) -> None:
        next_rc = 0.0
        while not self._stop.is_set():
            with self._lock:
                try:
                    self._drain()
                    now = time.monotonic()
                    if now >= next_rc and (self.throttle_us is not None or self.engage_us is not None):
                        next_rc = now + 0.1
                        self.link.send(self._override())
                except Exception:  # the SITL is gone or frozen: the test will say so
                    pass
            time.sleep(0.02)

    def _drain(self) -> None:
        tsys = self.link.target_system
        for t, m in self.link.recv_nonblocking():
            if m.get_srcSystem() != tsys:
                continue
            mtype = m.get_type()
            if mtype == "RC_CHANNELS":
                self.seen.rc.append((t, tuple(getattr(m, f"chan{i}_raw") for i in range(1, 17))))
            elif mtype == "SERVO_OUTPUT_RAW" and m.port == 0:
                self.seen.servo.append((t, tuple(getattr(m, f"servo{i}_raw") for i in range(1, 5))))
            elif mtype == "HEARTBEAT" and m.get_srcComponent() == self.link.target_component:
                armed = bool(m.base_mode & self.mavlink.MAV_MODE_FLAG_SAFETY_ARMED)
                self.seen.hb.append((t, int(m.custom_mode), armed))
            elif mtype == "GLOBAL_POSITION_INT":
                self.seen.alt.append((t, m.relative_alt * 1e-3))
            elif mtype == "STATUSTEXT":
                txt = m.text.decode("ascii", "replace") if isinstance(m.text, bytes) else m.text
                self.seen.texts.append((t, txt.rstrip("\x00")))

    # -- what the vehicle says ---------------------------------------------------------------
    def now(self) -> dict:
        """The newest mode, armed state, altitude and RC channels the vehicle reported."""
        with self._lock:
            self._drain()
            v = self.link.vehicle
            return {"mode": v.custom_mode, "mode_name": v.mode_name, "armed": v.armed,
                    "alt_m": self.seen.alt[-1][1] if self.seen.alt else float("nan"),
                    "rc": self.seen.rc[-1][1] if self.seen.rc else None,
                    "servo": self.seen.servo[-1][1] if self.seen.servo else None}

    def wait(self, cond, timeout_s: float, what: str) -> dict:
        t_end = time.monotonic() + timeout_s
        while True:
            s = self.now()
            if cond(s):
                return s
            if time.monotonic() > t_end:
                raise AssertionError(f"vehicle: not {what} within {timeout_s:g} s (now {s})")
            time.sleep(0.05)

    def close(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
        with self._lock:
            self.link.close()


@dataclass
class Field:
    """A SITL and the pilot flying it."""

    sitl: ArduCopterSitl
    pilot: Pilot
    log_dir: Path

    @property
    def ctl_url(self) -> str:
        return self.sitl.ctl_url


def _boot(root: Path, workdir: Path) -> Field:
    """A SITL on the ground, ready to arm (EKF position + 3D fix); the throttle is the
    simulated radio's (1000 us, idle: ArduCopter 4.7 arms only with the throttle at idle,
    "Arm: Throttle (RC3) is not neutral"), and RC7 has no autopilot function (copter.parm
    gives it SaveWaypoint), so it can be an engage switch."""
    from sitl_ctl.link.ardupilot_flight import wait_ready

    sitl = start_arducopter(root, workdir)
    pilot = None
    try:
        pilot = Pilot(sitl.pilot_url)  # the first client on 5760: the simulation starts
        pilot.link.wait_heartbeat(30.0)
        r = pilot.run(wait_ready, 60.0)
        if not r.ready:
            raise RuntimeError(f"ArduCopter SITL not ready within 60 s of wall time: {r.describe()}")
        pilot.set_param("RC7_OPTION", 0)
        pilot.start()
        return Field(sitl, pilot, workdir)
    except BaseException:
        if pilot is not None:
            pilot.close()
        sitl.stop()
        raise


@contextlib.contextmanager
def _field(root: Path, workdir: Path, airborne_m: float | None):
    f = _boot(root, workdir)
    try:
        if airborne_m is not None:
            from sitl_ctl.link.ardupilot_flight import takeoff

            f.pilot.run(takeoff, airborne_m, ready_timeout_s=10.0)
            f.pilot.throttle_us = 1500  # mid: ALT_HOLD holds the altitude
            time.sleep(0.3)
            f.pilot.set_mode("ALT_HOLD")  # the thesis's semi-automatic mode
        f.pilot.set_param("SIM_SPEEDUP", 1.0)
        yield f
    finally:
        f.pilot.close()
        f.sitl.stop()


@pytest.fixture(scope="session")
def arducopter_root() -> Path:
    root = arducopter_dir()
    if root is None:
        pytest.skip(f"{ENV} is not set: no ArduCopter SITL to fly (DIR with bin/arducopter and params/)")
    return root


@pytest.fixture
def arducopter_ground(arducopter_root, tmp_path):
    """A fresh ArduCopter SITL, disarmed on the ground and ready to arm, in real time."""
    with _field(arducopter_root, tmp_path / "sitl", None) as f:
        yield f


@pytest.fixture(scope="module")
def arducopter_hover(arducopter_root, tmp_path_factory):
    """One ArduCopter SITL per test module, hovering at 5 m in ALT_HOLD (the pilot took off in
    GUIDED and holds the throttle at mid), in real time. Tests share it in turn: each must
    leave it hovering in ALT_HOLD (which is what every exit path must do anyway)."""
    with _field(arducopter_root, tmp_path_factory.mktemp("sitl-hover"), 5.0) as f:
        yield f


def fly_cmd(url: str, *args: str) -> list[str]:
    """The ``sitl-ctl fly`` command line against ``url`` (this checkout's package)."""
    return [sys.executable, "-m", "sitl_ctl.cli", "fly", "--connect", url, *args]


def fly_env() -> dict:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(REPO)] + [p for p in env.get("PYTHONPATH", "").split(os.pathsep) if p])
    return env
