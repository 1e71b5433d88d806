"""``depthservo bench transport``: depth frames over Zenoh between two processes on loopback.

A child process publishes 320x240 float32 depth frames in the depthservo wire format
(:mod:`depthservo.hal.transport.wire`, congestion control BLOCK, as ``depthservo serve`` does) and, in the
same
run, the same number of bytes as a raw Zenoh put; this process subscribes and decodes them into
:class:`depthservo.hal.types.DepthFrame` (the proxy's path). Phase 1 sends at 30 Hz (raw and wire frames
interleaved, so both see the same load): one-way latency median and p99, from the sender's
monotonic clock (CLOCK_MONOTONIC, shared by the processes of one machine) to the decoded frame.
Phase 2 sends as fast as possible: the sustained frame rate with no loss (BLOCK never drops).

Figures: ``frames`` (wire frames received), ``lost``, ``median_latency_ms``, ``p99_latency_ms``,
``raw_median_latency_ms``, ``overhead_ratio`` (median / raw median), ``max_fps`` (wire, phase 2).
Goal: zero loss, median latency <= 1 ms, overhead <= 1.2x.

The same frames signed as ``depthservo serve`` signs them under access rules (the signature
trailer as the Zenoh attachment, HMAC-SHA256 over the payload where it lies) and checked as a
proxy checks them (:class:`depthservo.hal.transport.security.PublishedCheck`) are interleaved in
both phases: ``signed_median_latency_ms``, ``signed_p99_latency_ms``, ``signed_max_fps``,
``signing_overhead_ms`` (signed median - wire median: the cost of authenticating a frame).
"""

from __future__ import annotations

import argparse
import json
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import zenoh

from depthservo.hal.clock import WallClock
from depthservo.hal.transport import wire
from depthservo.hal.transport.security import PublishedCheck, Signer
from depthservo.hal.types import CameraIntrinsics, DepthFrame

WIDTH, HEIGHT, RATE_HZ = 320, 240, 30.0
KEYS = {
    "wire": "bench/transport/wire",
    "raw": "bench/transport/raw",
    "signed": "bench/transport/signed",
    "wire_flood": "bench/transport/wire_flood",
    "raw_flood": "bench/transport/raw_flood",
    "signed_flood": "bench/transport/signed_flood",
}
BENCH_USER, BENCH_PASSWORD = "device", "bench-password"
READY = "bench/transport/ready"
RAW_HEADER = struct.Struct("<dq")


def _config(listen: list[str], connect: list[str]) -> zenoh.Config:
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"peer"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("listen/endpoints", json.dumps(listen))
    cfg.insert_json5("connect/endpoints", json.dumps(connect))
    return cfg


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


# -- publisher (child process) ------------------------------------------------------------------------
def publish(port: int, n_paced: int, n_flood: int) -> None:
    session = zenoh.open(_config([], [f"tcp/127.0.0.1:{port}"]))
    try:
        ready = threading.Event()
        sub = session.liveliness().declare_subscriber(READY, lambda s: ready.set(), history=True)
        if not ready.wait(10.0):
            raise SystemExit("bench publisher: no subscriber")
        block = zenoh.CongestionControl.BLOCK
        pubs = {k: session.declare_publisher(v, congestion_control=block) for k, v in KEYS.items()}
        intr = CameraIntrinsics(262.5, 262.5, 159.5, 119.5, WIDTH, HEIGHT)
        depth = np.random.default_rng(0).uniform(0.5, 4.0, (HEIGHT, WIDTH)).astype(np.float32)
        # the raw message has exactly the size of the wire message: same bytes, no format
        size = len(wire.encode_depth_frame(DepthFrame(depth, intr, 0.0, "camera", 0)))
        raw = bytearray(size)
        raw[RAW_HEADER.size : RAW_HEADER.size + depth.nbytes] = depth.tobytes()
        clock = WallClock()
        clock.sleep_until(clock.now() + 0.3)  # let the subscriptions propagate

        buffers: dict[str, bytearray | None] = {k: None for k in KEYS}
        signer = Signer(BENCH_USER, BENCH_PASSWORD)

        def send_wire(key: str, seq: int) -> None:
            # as the device server does: a fresh DepthFrame, encoded into a reused buffer (signed,
            # under access rules: the trailer as the attachment, computed where the buffer lies)
            frame = DepthFrame(depth, intr, time.monotonic(), "camera", seq)
            buffers[key] = out = wire.encode_depth_frame(frame, buffers[key])
            if key.startswith("signed"):
                pubs[key].put(out, attachment=signer.attachment(out, KEYS[key]))
            else:
                pubs[key].put(out)

        def send_raw(key: str, seq: int) -> None:
            RAW_HEADER.pack_into(raw, 0, time.monotonic(), seq)
            pubs[key].put(raw)

        period = 1.0 / RATE_HZ
        t_next = clock.now()
        for i in range(n_paced):
            send_wire("wire", i)
            clock.sleep_until(t_next + period / 3)
            send_raw("raw", i)
            clock.sleep_until(t_next + 2 * period / 3)
            send_wire("signed", i)
            t_next += period
            clock.sleep_until(t_next)
        for i in range(n_flood):
            send_wire("wire_flood", i)
        clock.sleep_until(clock.now() + 0.5)
        for i in range(n_flood):
            send_raw("raw_flood", i)
        clock.sleep_until(clock.now() + 0.5)
        for i in range(n_flood):
            send_wire("signed_flood", i)
        clock.sleep_until(clock.now() + 1.0)
        sub.undeclare()
    finally:
        session.close()


# -- subscriber (this process) ----------------------------------------------------------------------------
class _Collector:
    def __init__(self) -> None:
        self.lock = threading.Lock()
        self.latency: dict[str, list[float]] = {k: [] for k in KEYS}
        self.arrival: dict[str, list[float]] = {k: [] for k in KEYS}
        self.seqs: dict[str, set[int]] = {k: set() for k in KEYS}
        self.bad = 0
        self.check = PublishedCheck({BENCH_USER: BENCH_PASSWORD}, [BENCH_USER])

    def wire_cb(self, name: str) -> Any:
        def cb(sample: zenoh.Sample) -> None:
            try:
                payload = sample.payload.to_bytes()
                if name.startswith("signed"):  # as a proxy under access rules checks it
                    att = sample.attachment
                    self.check.sample(payload, att.to_bytes() if att else None, KEYS[name], "bench", None)
                msg = wire.decode(payload)  # read-only views, as the proxy
                frame = wire.decode_depth_frame(msg)
            except Exception:
                with self.lock:
                    self.bad += 1
                return
            now = time.monotonic()
            with self.lock:
                self.latency[name].append(now - frame.timestamp)
                self.arrival[name].append(now)
                self.seqs[name].add(frame.sequence)

        return cb

    def raw_cb(self, name: str) -> Any:
        def cb(sample: zenoh.Sample) -> None:
            data = sample.payload.to_bytes()
            now = time.monotonic()
            stamp, seq = RAW_HEADER.unpack_from(data)
            with self.lock:
                self.latency[name].append(now - stamp)
                self.arrival[name].append(now)
                self.seqs[name].add(seq)

        return cb


def _ms(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values) * 1e3, q)) if values else float("nan")


def _fps(arrivals: list[float]) -> float:
    if len(arrivals) < 2:
        return float("nan")
    return (len(arrivals) - 1) / (max(arrivals) - min(arrivals))


def run(quick: bool = False) -> dict[str, object]:
    n_paced, n_flood = (45, 500) if quick else (300, 10_000)
    port = _free_port()
    session = zenoh.open(_config([f"tcp/127.0.0.1:{port}"], []))
    col = _Collector()
    subs = [
        session.declare_subscriber(KEYS[k], col.raw_cb(k) if k.startswith("raw") else col.wire_cb(k))
        for k in KEYS
    ]
    token = session.liveliness().declare_token(READY)
    root = Path(__file__).resolve().parents[2]
    child = subprocess.Popen(
        [sys.executable, "-m", "depthservo.tools.bench.transport", "--publish",
         str(port), str(n_paced), str(n_flood)],
        cwd=root,
    )
    try:
        budget = 60.0 + n_paced / RATE_HZ + n_flood * 0.02
        try:
            child.wait(budget)
        except subprocess.TimeoutExpired:
            child.kill()
            child.wait()
        deadline = time.monotonic() + 2.0
        while time.monotonic() < deadline:
            with col.lock:
                done = len(col.seqs["signed_flood"]) >= n_flood
            if done:
                break
            time.sleep(0.01)
    finally:
        for s in subs:
            s.undeclare()
        token.undeclare()
        session.close()
        if child.poll() is None:
            child.kill()
    with col.lock:
        lost_wire = (n_paced - len(col.seqs["wire"])) + (n_flood - len(col.seqs["wire_flood"]))
        lost_raw = (n_paced - len(col.seqs["raw"])) + (n_flood - len(col.seqs["raw_flood"]))
        lost_signed = (n_paced - len(col.seqs["signed"])) + (n_flood - len(col.seqs["signed_flood"]))
        med, raw_med = _ms(col.latency["wire"], 50), _ms(col.latency["raw"], 50)
        signed_med = _ms(col.latency["signed"], 50)
        return {
            "frames": len(col.seqs["wire"]) + len(col.seqs["wire_flood"]),
            "lost": lost_wire + col.bad,
            "median_latency_ms": med,
            "p99_latency_ms": _ms(col.latency["wire"], 99),
            "raw_median_latency_ms": raw_med,
            "raw_p99_latency_ms": _ms(col.latency["raw"], 99),
            "overhead_ratio": med / raw_med if raw_med > 0 else float("nan"),
            "max_fps": _fps(col.arrival["wire_flood"]),
            "raw_max_fps": _fps(col.arrival["raw_flood"]),
            "raw_lost": lost_raw,
            "flood_median_latency_ms": _ms(col.latency["wire_flood"], 50),
            "signed_median_latency_ms": signed_med,
            "signed_p99_latency_ms": _ms(col.latency["signed"], 99),
            "signed_max_fps": _fps(col.arrival["signed_flood"]),
            "signed_lost": lost_signed,
            "signing_overhead_ms": signed_med - med,
            "frame_bytes": WIDTH * HEIGHT * 4,
            "publisher_exit_code": child.returncode if child.returncode is not None else -1,
        }


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m tools.bench.transport")
    ap.add_argument("--publish", nargs=3, type=int, metavar=("PORT", "PACED", "FLOOD"))
    ap.add_argument("--quick", action="store_true")
    a = ap.parse_args(argv)
    if a.publish:
        publish(*a.publish)
        return 0
    print(json.dumps(run(a.quick)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
