#!/usr/bin/env python3
"""Print our estimator's attitude and position error against SIMSTATE on a recorded
ArduCopter SITL tlog (default: the test data), beside the EKF3's, with the variants that show
where the error comes from: the second IMU, stamps taken as measurement times (no
ARDUPILOT_TIMING), every repeated compass reading used as new, and Thunder Bay's field.

    PYTHONPATH=. .venv/bin/python tools/sitl_estimation_report.py [TLOG]
"""
from __future__ import annotations

import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from sitl_ctl.estimation.ecf import EcfParams  # noqa: E402
from sitl_ctl.estimation.estimator import EstimatorParams  # noqa: E402
from sitl_ctl.link.decode import Decoder  # noqa: E402
from sitl_ctl.replay.accuracy import estimator_accuracy  # noqa: E402

LOG = Path(__file__).resolve().parents[1] / "tests" / "data" / "arducopter_sitl_flight.tlog"
THUNDER_BAY_2018 = (0.15605, -0.01041, 0.54099)  # the field the filter had hard-coded


def _line(name: str, a: dict) -> str:
    return (f"| {name} | {a['roll_rms_deg']:.3f} | {a['pitch_rms_deg']:.3f} | {a['yaw_rms_deg']:.3f} | "
            f"{a['angle_rms_deg']:.3f} | {a['horizontal_rms_m']:.3f} |")


def main() -> int:
    log = Path(sys.argv[1]) if len(sys.argv) > 1 else LOG
    cases = {
        "ours: WMM field, ARDUPILOT_TIMING, RAW_IMU": {},
        "ours, SCALED_IMU2 (second IMU and compass)": {"imu": "SCALED_IMU2"},
        "ours, stamps taken as measurement times": {"decoder": Decoder(gps_raw_velocity=True)},
        "  ... and every repeated compass reading as new": {"decoder": Decoder(gps_raw_velocity=True, mag_repeat_s=0.0)},
        "ours, Thunder Bay 2018 field (configured)": {
            "params": EstimatorParams(ecf=EcfParams(mag_field_ned=THUNDER_BAY_2018))},
    }
    print("| RMS against SIMSTATE | roll ° | pitch ° | yaw ° | angle ° | horizontal m |")
    print("|---|---|---|---|---|---|")
    results = {}
    for name, kw in cases.items():
        results[name] = estimator_accuracy(log, **kw)
        print(_line(name, results[name]["ours"]))
    r = next(iter(results.values()))
    print(_line("EKF3 (ATTITUDE, GLOBAL_POSITION_INT)", r["ekf3"]))
    f = r["reference_field"]
    print(f"\n{log.name}: {r['duration_s']:.1f} s, {r['ours']['n']} SIMSTATE samples compared; "
          f"{f['model']} at the first fix: D {f['declination_deg']:.2f}°, I {f['inclination_deg']:.2f}°, "
          f"F {f['intensity_gauss']:.4f} G (year {f['year']:.2f})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
