"""pytest fixtures: a real PX4 SITL (SIH, no Gazebo) for the tests marked ``sitl``.

``SITL_CTL_PX4=DIR`` names an unpacked px4-sih build (``DIR/bin/px4``, ``DIR/etc``); without
it the tests that use these fixtures are skipped with a one-line reason.

Each PX4 gets its own run directory (parameters.bson, logs) and instance number ``-i N``,
which shifts its ports: the offboard link listens on 14580 + N and sends to 14540 + N (where
sitl-ctl listens), the GCS link listens on 18570 + N. N is picked among 1..9 where those
ports are free. PX4 sets MAV_SYS_ID = N + 1. It is stopped by its PID on every exit path
(SIGTERM, then SIGKILL after 5 s).

The pilot / GCS role is MAVSDK on the GCS port (the peer a PX4 user would have: QGC or a
MAVSDK script): it arms, takes off with PX4's own takeoff, and reads the flight mode as
an independent observer; sitl-ctl alone owns the offboard port.
"""
from __future__ import annotations

import asyncio
import os
import signal
import socket
import subprocess
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ENV = "SITL_CTL_PX4"
TAKEOFF_ALT_M = 5.0


def px4_dir() -> Path | None:
    d = os.environ.get(ENV)
    if not d:
        return None
    p = Path(d)
    return p if (p / "bin" / "px4").is_file() and (p / "etc").is_dir() else None


def _skip_reason() -> str:
    d = os.environ.get(ENV)
    if not d:
        return f"{ENV} not set (a directory holding an unpacked px4-sih: bin/px4, etc/)"
    return f"{ENV}={d} holds no bin/px4 and etc/"


def _udp_free(port: int) -> bool:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        s.bind(("127.0.0.1", port))
        return True
    except OSError:
        return False
    finally:
        s.close()


def _ports(n: int) -> tuple[int, ...]:
    return 14540 + n, 14580 + n, 18570 + n, 14280 + n, 13030 + n, 19450 + n


def free_instance() -> int:
    for n in range(1, 10):
        if all(_udp_free(p) for p in _ports(n)):
            return n
    raise RuntimeError("no PX4 instance 1..9 has its UDP ports free")


@dataclass
class Px4Sitl:
    root: Path
    run_dir: Path
    instance: int
    proc: subprocess.Popen | None = None
    boot_s: float = float("nan")
    takeoff_s: list = field(default_factory=list)

    @property
    def pid(self) -> int:
        return self.proc.pid

    @property
    def sysid(self) -> int:
        return self.instance + 1

    @property
    def offboard_url(self) -> str:
        """Where sitl-ctl connects (``fly --connect``)."""
        return f"udpin:127.0.0.1:{14540 + self.instance}"

    @property
    def gcs_url(self) -> str:
        """MAVSDK's address of PX4's GCS link."""
        return f"udpout://127.0.0.1:{18570 + self.instance}"

    @property
    def log_path(self) -> Path:
        return self.run_dir / "px4.out"

    def output(self) -> str:
        return self.log_path.read_text(errors="replace") if self.log_path.exists() else ""

    def start(self, timeout_s: float = 60.0) -> "Px4Sitl":
        env = dict(os.environ, PX4_SYS_AUTOSTART="10040", PX4_SIMULATOR="sihsim", PX4_SIM_MODEL="sihsim_quadx")
        self.run_dir.mkdir(parents=True, exist_ok=True)
        out = open(self.log_path, "wb")
        t0 = time.monotonic()
        self.proc = subprocess.Popen([str(self.root / "bin" / "px4"), "-d", "-w", str(self.run_dir),
                                      "-i", str(self.instance), str(self.root / "etc")],
                                     cwd=self.run_dir, env=env, stdout=out, stderr=subprocess.STDOUT,
                                     stdin=subprocess.DEVNULL, start_new_session=True)
        out.close()
        while time.monotonic() - t0 < timeout_s:
            if "Ready for takeoff" in self.output():
                self.boot_s = time.monotonic() - t0
                return self
            if self.proc.poll() is not None:
                raise RuntimeError(f"px4 exited with {self.proc.returncode}:\n{self.output()[-2000:]}")
            time.sleep(0.2)
        raise RuntimeError(f"px4 not ready for takeoff within {timeout_s:g} s:\n{self.output()[-2000:]}")

    def stop(self) -> None:
        if self._gcs is not None:
            self._gcs.close()
            self._gcs = None
        p = self.proc
        if p is None or p.poll() is not None:
            return
        try:
            os.kill(p.pid, signal.SIGCONT)  # a test may have stopped it
            os.kill(p.pid, signal.SIGTERM)
            p.wait(5.0)
        except subprocess.TimeoutExpired:
            os.kill(p.pid, signal.SIGKILL)
            p.wait(5.0)
        except ProcessLookupError:
            pass

    # -- the GCS / pilot role (MAVSDK) ---------------------------------------------------
    # One MAVSDK peer for PX4's life, on its own thread and event loop: PX4's UDP link keeps
    # answering the first address that spoke to it, so a second client on a new port would
    # hear nothing.
    _gcs: "_Gcs | None" = None

    def _with_system(self, fn, timeout_s: float):
        if self._gcs is None:
            self._gcs = _Gcs(self.gcs_url)
        return self._gcs.run(fn, timeout_s)

    def flight_mode(self) -> str:
        """The flight mode as MAVSDK reads it (FlightMode name: HOLD, OFFBOARD, POSCTL, ...)."""
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        async def fn(system):
            async for m in TelemetryAsync(system).subscribe_flight_mode():
                return m.name

        return self._with_system(fn, 30.0)

    def joystick(self, z: float | None, x: float = 0.0, y: float = 0.0, r: float = 0.0) -> None:
        """The pilot's joystick on the GCS link (MAVSDK manual_control at 25 Hz, as a GCS sends
        it): z is the throttle 0..1, x/y/r -1..1; ``z=None`` lets go (PX4 then counts its
        manual input as lost)."""
        if self._gcs is None:
            self._gcs = _Gcs(self.gcs_url)
        self._gcs.joystick(None if z is None else (x, y, z, r))

    def takeoff(self, alt_m: float = TAKEOFF_ALT_M, timeout_s: float = 60.0) -> None:
        """Armed and holding (HOLD = AUTO.LOITER) at ``alt_m`` above home; no-op when already."""
        from mavsdk.asyncio.plugins.action import ActionAsync
        from mavsdk.asyncio.plugins.telemetry import TelemetryAsync

        async def fn(system):
            tel, act = TelemetryAsync(system), ActionAsync(system)
            t0 = time.monotonic()
            pos = await _first(tel.subscribe_position())
            mode = await _first(tel.subscribe_flight_mode())
            armed = await _first(tel.subscribe_armed())
            if armed and mode.name == "HOLD" and pos.relative_altitude_m > alt_m - 1.0:
                return
            if armed and pos.relative_altitude_m > 1.0:  # airborne elsewhere: hold it there
                await act.hold()
            else:
                await act.set_takeoff_altitude(alt_m)
                await act.arm()
                await act.takeoff()
            async for p in tel.subscribe_position():
                if p.relative_altitude_m > alt_m - 0.5 or time.monotonic() - t0 > timeout_s:
                    break
            async for m in tel.subscribe_flight_mode():  # PX4 holds (LOITER) once the takeoff is done
                if m.name == "HOLD" or time.monotonic() - t0 > timeout_s:
                    break
            self.takeoff_s.append(time.monotonic() - t0)

        self._with_system(fn, timeout_s + 20.0)


class _Gcs:
    """A MAVSDK ground station on a background thread; ``run(fn)`` awaits ``fn(system)`` there."""

    def __init__(self, url: str, timeout_s: float = 20.0) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, name="mavsdk-gcs", daemon=True)
        self.thread.start()
        self.sdk = None
        self.system = None

        async def connect():
            from mavsdk.asyncio import ComponentType, Configuration, Mavsdk

            self.sdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await self.sdk.__aenter__()
            await self.sdk.add_any_connection(url)
            self.system = await self.sdk.first_autopilot(timeout_s=15.0)
            assert self.system is not None, "MAVSDK found no PX4 on its GCS port"

        asyncio.run_coroutine_threadsafe(connect(), self.loop).result(timeout_s)
        self._sticks = None
        self._stick_task = None

    def joystick(self, sticks) -> None:
        from mavsdk.asyncio.plugins.manual_control import ManualControlAsync

        async def stream():  # 25 Hz on a deadline grid, as a GCS sends its joystick
            mc = ManualControlAsync(self.system)
            t_next = self.loop.time()
            while self._sticks is not None:
                x, y, z, r = self._sticks
                await mc.set_manual_control_input(x, y, z, r)
                t_next += 0.04
                await asyncio.sleep(max(0.0, t_next - self.loop.time()))

        def set_():
            self._sticks = sticks
            if sticks is not None and (self._stick_task is None or self._stick_task.done()):
                self._stick_task = self.loop.create_task(stream())

        self.loop.call_soon_threadsafe(set_)

    def run(self, fn, timeout_s: float):
        return asyncio.run_coroutine_threadsafe(asyncio.wait_for(fn(self.system), timeout_s), self.loop).result(
            timeout_s + 5.0)

    def close(self) -> None:
        self.joystick(None)

        async def bye():
            if self._stick_task is not None:
                await asyncio.wait_for(self._stick_task, 2.0)
            if self.sdk is not None:
                await self.sdk.__aexit__(None, None, None)

        try:
            asyncio.run_coroutine_threadsafe(bye(), self.loop).result(10.0)
        finally:
            self.loop.call_soon_threadsafe(self.loop.stop)
            self.thread.join(5.0)


async def _first(gen, timeout_s: float = 10.0):
    async def take():
        async for x in gen:
            return x

    return await asyncio.wait_for(take(), timeout_s)


@pytest.fixture(scope="module")
def px4_sitl(tmp_path_factory):
    """A PX4 SIH booted to "Ready for takeoff", its own run directory and instance."""
    root = px4_dir()
    if root is None:
        pytest.skip(_skip_reason())
    sitl = Px4Sitl(root, tmp_path_factory.mktemp("px4"), free_instance())
    try:
        sitl.start()
        yield sitl
    finally:
        sitl.stop()


@pytest.fixture
def px4_airborne(px4_sitl):
    """The module's PX4 armed and holding at TAKEOFF_ALT_M (taken off with PX4's own takeoff)."""
    px4_sitl.takeoff()
    return px4_sitl
