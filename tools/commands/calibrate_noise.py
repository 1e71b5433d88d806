"""``depthservo calibrate-noise RECORDING --camera kinect|realsense|tof --out DIR``: fit the simulated
camera to a recording (:mod:`depthservo.tools.noise_calibration`)."""

from __future__ import annotations

import argparse

CAMERAS = ("kinect", "realsense", "tof")  # depthservo.tools.noise_calibration.CAMERAS (imported when run)


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "calibrate-noise",
        help="fit the simulated camera's noise model to a recording (TUM folder): params.yaml + report",
    )
    p.add_argument("recording", metavar="RECORDING", help="TUM RGB-D folder (depth.txt, depth/*.png)")
    p.add_argument("--camera", choices=CAMERAS, default="kinect", help="sensor family (default kinect)")
    p.add_argument("--out", required=True, help="output folder: params.yaml, report.md, noise_vs_depth.png")
    p.add_argument("--max-frames", type=int, default=None, help="use only the first N frames")
    p.add_argument("--modulation-hz", type=float, default=20e6, help="tof: modulation frequency (20 MHz)")
    p.add_argument(
        "--wall-reflectivity", type=float, default=0.9, help="tof: IR reflectivity of the recorded wall (0.9)"
    )
    p.add_argument("--integration-time", type=float, default=0.008, help="tof: integration time (s) (0.008)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from depthservo.tools.noise_calibration import calibrate, write_calibration

    tof = (
        {
            "modulation_hz": args.modulation_hz,
            "wall_reflectivity": args.wall_reflectivity,
            "integration_time_s": args.integration_time,
        }
        if args.camera == "tof"
        else {}
    )
    cal = calibrate(args.recording, args.camera, args.max_frames, **tof)
    paths = write_calibration(cal, args.out)
    width = max(len(row[0]) for row in cal.table)
    print(f"{cal.camera} -> {cal.backend} ({args.recording})")
    print(f"{'statistic':<{width}}  {'recording':>22}  model")
    for name, real, model in cal.table:
        print(f"{name:<{width}}  {real:>22}  {model}")
    for note in cal.notes:
        print(f"note: {note}")
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0
