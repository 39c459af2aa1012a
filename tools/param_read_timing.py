#!/usr/bin/env python3
"""Preflight's parameter reads on the real ArduCopter SITL: one PARAM_REQUEST_READ round trip
at a time (``ParamClient.read_async``) against up to 8 in flight (``read_many_async``), the
same 34 names ``fly`` reads for angles, three times each; prints the times and whether the
values agree.

    SITL_CTL_ARDUCOPTER=DIR nice -n 10 .venv/bin/python tools/param_read_timing.py
"""
from __future__ import annotations

import asyncio
import os
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))
sys.path.insert(0, str(REPO / "tests"))

NAMES = ["ANGLE_MAX", "RC_OVERRIDE_TIME", "GUID_OPTIONS", "SCHED_LOOP_RATE", "PILOT_Y_RATE", "PILOT_Y_EXPO",
         "RCMAP_ROLL", "RCMAP_PITCH", "RCMAP_THROTTLE", "RCMAP_YAW", "MOT_THST_HOVER", "PILOT_SPEED_UP",
         "PILOT_SPEED_DN", "THR_DZ"] + [f"RC{c}_{s}" for c in (1, 2, 3, 4) for s in ("MIN", "TRIM", "MAX", "DZ", "REVERSED")]


async def _compare(url: str) -> None:
    from sitl_ctl.link.connection import open_link
    from sitl_ctl.link.params import ParamClient

    link = open_link(url, connect_timeout_s=10.0)
    try:
        await link.wait_heartbeat_async(10.0)
        for _ in range(3):
            t0 = time.monotonic()
            one = {n: await ParamClient(link).read_async(n, 0.3, 2) for n in NAMES}
            t1 = time.monotonic()
            many = await ParamClient(link).read_many_async(NAMES, 0.3, 2)
            t2 = time.monotonic()
            print(f"{len(NAMES)} names: one by one {t1 - t0:.3f} s, pipelined {t2 - t1:.3f} s, same values "
                  f"{one == many}, missing {[n for n, v in many.items() if v is None]}", flush=True)
    finally:
        link.close()


def main() -> int:
    root = os.environ.get("SITL_CTL_ARDUCOPTER")
    if not root:
        print("set SITL_CTL_ARDUCOPTER=DIR (bin/arducopter, params/)", file=sys.stderr)
        return 2
    from sitl_arducopter import _field

    with tempfile.TemporaryDirectory() as tmp, _field(Path(root), Path(tmp) / "sitl", None) as f:
        asyncio.run(_compare(f.ctl_url))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
