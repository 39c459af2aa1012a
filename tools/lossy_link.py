"""What a session does over a lossy, delayed link: a loopback UDP proxy between `fly` and the
embedded vehicle drops and delays datagrams; one flight per loss rate.

    PYTHONPATH=. .venv/bin/python tools/lossy_link.py --loss 0,1,5,20,50 --delay-ms 20 --jitter-ms 10

The vehicle listens on UDP (``udpin``, one MAVLink message per datagram, as a telemetry
radio or a UDP bridge delivers them) on the wall clock (lockstep cannot run over a lossy
link: a lost tick message stops simulated time). The proxy (``LossyProxy``, a thread) drops
each datagram, in each direction independently, with probability ``loss`` and delivers the
rest ``delay`` +- ``jitter`` later (uniform; order may change, as on a real radio link);
its random numbers are seeded. Each flight: two-step, hover, angles output at ``--rate``, engaged at once,
``--duration`` s. Printed per loss rate: how the session ended, the ticks flown, the RMSE,
the overruns, the datagrams the proxy dropped, and whether the vehicle's overrides were
released at the end (seen in the vehicle itself, after the session returned).
"""
from __future__ import annotations

import argparse
import asyncio
import heapq
import select
import socket
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np


class LossyProxy(threading.Thread):
    """UDP relay 127.0.0.1:port <-> ``upstream`` dropping and delaying datagrams."""

    def __init__(self, upstream: tuple[str, int], loss: float, delay_s: float, jitter_s: float, seed: int = 0):
        super().__init__(daemon=True)
        self.front = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.front.bind(("127.0.0.1", 0))
        self.back = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.back.bind(("127.0.0.1", 0))
        self.upstream = upstream
        self.port = self.front.getsockname()[1]
        self.loss, self.delay_s, self.jitter_s = float(loss), float(delay_s), float(jitter_s)
        self.rng = np.random.default_rng(seed)
        self.client = None
        self._queue: list = []
        self._n = 0
        self._halt = threading.Event()
        self.stats = {"up": 0, "down": 0, "dropped_up": 0, "dropped_down": 0}

    def _schedule(self, data: bytes, sock, addr, direction: str) -> None:
        self.stats[direction] += 1
        if self.rng.random() < self.loss:
            self.stats["dropped_" + direction] += 1
            return
        t = time.monotonic() + max(0.0, self.delay_s + self.jitter_s * (2.0 * self.rng.random() - 1.0))
        self._n += 1
        heapq.heappush(self._queue, (t, self._n, data, sock, addr))

    def run(self) -> None:
        while not self._halt.is_set():
            now = time.monotonic()
            while self._queue and self._queue[0][0] <= now:
                _, _, data, sock, addr = heapq.heappop(self._queue)
                try:
                    sock.sendto(data, addr)
                except OSError:
                    pass
            timeout = 0.01 if not self._queue else max(0.0, min(0.01, self._queue[0][0] - now))
            r, _, _ = select.select([self.front, self.back], [], [], timeout)
            for s in r:
                try:
                    data, addr = s.recvfrom(65536)
                except OSError:
                    continue
                if s is self.front:
                    self.client = addr
                    self._schedule(data, self.back, self.upstream, "up")
                elif self.client is not None:
                    self._schedule(data, self.front, self.client, "down")

    def stop(self) -> None:
        self._halt.set()
        self.join(2.0)
        self.front.close()
        self.back.close()


def flight(loss: float, delay_s: float, jitter_s: float, duration_s: float, log_dir: Path, seed: int,
           rate_hz: float = 50.0) -> dict:
    from sitl_ctl.runtime.pipeline import PipelineConfig
    from sitl_ctl.runtime.session import Session, SessionOptions
    from sitl_ctl.sim.vehicle import EmbeddedVehicle, VehicleConfig

    veh = EmbeddedVehicle(VehicleConfig(listen="udpin:127.0.0.1:0", start_mode="ALT_HOLD", seed=seed),
                          mode="thread").start()
    proxy = LossyProxy(("127.0.0.1", veh.port), loss, delay_s, jitter_s, seed)
    proxy.start()
    try:
        cfg = PipelineConfig(controller="two-step", trajectory="hover", time_base="wall", rate_hz=rate_hz)
        opts = SessionOptions(url=f"udpout:127.0.0.1:{proxy.port}", pipeline=cfg, log_dir=log_dir, engage_now=True,
                              set_mode=True, duration_s=duration_s, stream_check_s=1.0)
        res = asyncio.run(Session(opts).run())
        time.sleep(delay_s + jitter_s + 0.05)  # the last release in flight
        sim = veh.server.sim
        released = all(not sim.override_active(c) for c in (1, 2, 4))
    finally:
        proxy.stop()
        veh.stop()
    return {"loss": loss, "end_reason": res.end_reason, "detail": res.detail, "ticks": res.ticks,
            "rmse_m": res.tracking.get("rmse_position_m"), "overruns": res.loop.get("overruns"),
            "dropped": proxy.stats["dropped_up"] + proxy.stats["dropped_down"],
            "datagrams": proxy.stats["up"] + proxy.stats["down"], "released": released,
            "releases_sent": res.releases_sent}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--loss", default="0,1,5,20,50", help="loss rates in percent, comma-separated")
    ap.add_argument("--delay-ms", type=float, default=20.0)
    ap.add_argument("--jitter-ms", type=float, default=10.0)
    ap.add_argument("--duration", type=float, default=10.0, help="flight duration, s")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--rate", type=float, default=50.0, help="control rate, Hz (the vehicle, the proxy and fly "
                    "share one process here)")
    a = ap.parse_args(argv)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for pct in (float(x) for x in a.loss.split(",")):
            r = flight(pct / 100.0, a.delay_ms / 1e3, a.jitter_ms / 1e3, a.duration, Path(tmp) / f"loss{pct:g}", a.seed,
                       a.rate)
            rows.append(r)
            print(f"  loss {pct:g} %: {r['end_reason']} after {r['ticks']} ticks", file=sys.stderr, flush=True)
    print(f"lossy_link: two-step hover, angles, {a.rate:g} Hz, {a.duration:g} s on the wall clock; each datagram dropped with "
          f"the loss rate (each direction), the rest delayed {a.delay_ms:g} +- {a.jitter_ms:g} ms")
    print("| loss | ended | ticks | RMSE (mm) | overruns | dropped / datagrams | released on the vehicle |")
    print("|-----:|-------|------:|----------:|---------:|--------------------:|:-----------------------:|")
    for r in rows:
        rmse = "-" if r["rmse_m"] is None else f"{1e3 * r['rmse_m']:.2f}"
        print(f"| {100 * r['loss']:g} % | {r['end_reason']} | {r['ticks']} | {rmse} | {r['overruns']} | "
              f"{r['dropped']} / {r['datagrams']} | {'yes' if r['released'] else 'NO'} |")
    for r in rows:
        print(f"  {100 * r['loss']:g} %: {r['detail']}")
    return 0 if all(r["released"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
