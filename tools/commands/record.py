"""``depthservo record CONFIG --device NAME --out PATH [--format tum|rosbag2|mcap]``: record a rig's
depth camera (and, in a bag, its other devices) (:mod:`depthservo.tools.recording`)."""

from __future__ import annotations

import argparse

from depthservo.hal.cameras.tum_format import DEPTH_SCALE
from depthservo.hal.config import load_rig
from depthservo.tools.recording import FORMATS, record_rig


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "record", help="record a rig's depth camera (TUM RGB-D folder, or a ROS 2 bag with all its devices)"
    )
    p.add_argument("config", metavar="CONFIG", help="rig YAML file")
    p.add_argument("--device", required=True, help="name of the depth camera in the rig")
    p.add_argument("--out", required=True, help="output folder (created; a bag folder for rosbag2/mcap)")
    p.add_argument("--format", choices=FORMATS, default="tum",
                   help="tum (PNG folder), rosbag2 (sqlite3 bag) or mcap (MCAP bag, opens in Foxglove)")
    p.add_argument("--depth-encoding", choices=("32FC1", "16UC1"), default="32FC1",
                   help="bag depth images: float32 metres (exact) or uint16 millimetres")
    stop = p.add_mutually_exclusive_group()
    stop.add_argument("--frames", type=int, help="number of frames to record (default 100)")
    stop.add_argument("--duration", type=float, help="seconds of (rig clock) time to record")
    p.add_argument("--depth-scale", type=float, default=DEPTH_SCALE, help="TUM PNG units per metre (5000)")
    p.add_argument("--force", action="store_true", help="overwrite an existing recording")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    config = load_rig(args.config)
    summary = record_rig(
        config, args.device, args.out, args.frames, args.duration, args.depth_scale, args.config,
        args.force, args.format, args.depth_encoding,
    )
    extras = [
        what for what, present in (("colour", summary.with_color), ("ground truth", summary.with_groundtruth))
        if present
    ] + list(summary.streams if args.format != "tum" else ())
    print(
        f"recorded {summary.frames} frames of {args.device} ({summary.duration_s:.2f} s"
        f"{', with ' + ', '.join(extras) if extras else ''}) to {args.out} ({args.format})"
    )
    return 0
