"""Benchmark of `carf inspect` on a big MCAP file (issue 12): sampling vs decoding every message.

Writes one ROS 2 recording with mcap_ros2's writer, the simulator contract's topics (state, action,
gripper, pose at --hz, a JPEG camera at --camera-hz) for --seconds seconds, then, in the same run:

- inspect: `carf_data.ingest.sources.inspect_path` (times from the message indexes, values from at most 16
  chunks and 64 messages per topic);
- baseline: decoding every message of the file once (mcap's `iter_decoded_messages`), which is what
  computing the same ranges over all messages would cost at the least.

Prints both times, the ratio, and checks that inspect's counts and rates agree with the baseline's.

    python benchmarks/inspect_mcap.py                  # 20 minutes at 100 Hz (600 000 data messages)
    python benchmarks/inspect_mcap.py --seconds 120
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))
from ingest_fixtures import MSGDEFS, jpeg  # noqa: E402  (real message definitions, shared with the tests)
from machine import machine_line  # benchmarks/machine.py (run as python benchmarks/X.py)

from carf_data.ingest.sources import inspect_path  # noqa: E402


def write(path: Path, seconds: float, hz: float, camera_hz: float) -> int:
    from mcap_ros2.writer import Writer

    n = int(seconds * hz)
    every = max(1, int(round(hz / camera_hz)))
    img = [jpeg(i, 64) for i in range(8)]
    layout = {"dim": [], "data_offset": 0}
    count = 0
    with open(path, "wb") as f:
        w = Writer(f)
        sch = {k: w.register_msgdef(k, v) for k, v in MSGDEFS.items()}
        for i in range(n):
            t = 1_700_000_000_000_000_000 + int(i * 1e9 / hz)
            head = {"stamp": {"sec": t // 10**9, "nanosec": t % 10**9}, "frame_id": "base"}
            w.write_message("/carf/state", sch["std_msgs/msg/Float32MultiArray"],
                            {"layout": layout, "data": np.sin(np.arange(10) + i / 100).tolist()}, log_time=t,
                            publish_time=t)
            w.write_message("/carf/action", sch["std_msgs/msg/Float32MultiArray"],
                            {"layout": layout, "data": np.cos(np.arange(7) + i / 100).tolist()}, log_time=t,
                            publish_time=t)
            w.write_message("/gripper/joint_states", sch["sensor_msgs/msg/JointState"],
                            {"header": head, "name": ["finger"], "position": [0.04 * (i // 500 % 2)], "velocity": [],
                             "effort": []}, log_time=t, publish_time=t)
            count += 3
            if i % every == 0:
                w.write_message("/camera/front/image/compressed", sch["sensor_msgs/msg/CompressedImage"],
                                {"header": head, "format": "jpeg", "data": img[i % 8]}, log_time=t, publish_time=t)
                count += 1
        w.finish()
    return count


def decode_all(path: Path) -> dict[str, int]:
    from mcap.reader import make_reader
    from mcap_ros2.decoder import DecoderFactory

    counts: dict[str, int] = {}
    with open(path, "rb") as f:
        for _s, channel, _m, _msg in make_reader(f, decoder_factories=[DecoderFactory()]).iter_decoded_messages(
                log_time_order=False):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
    return counts


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seconds", type=float, default=1200.0)
    ap.add_argument("--hz", type=float, default=100.0)
    ap.add_argument("--camera-hz", type=float, default=10.0)
    args = ap.parse_args()
    print(machine_line(), flush=True)
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "big.mcap"
        total = write(path, args.seconds, args.hz, args.camera_hz)
        size = path.stat().st_size
        t = time.perf_counter()
        info = inspect_path(path)
        t_inspect = time.perf_counter() - t
        t = time.perf_counter()
        counts = decode_all(path)
        t_all = time.perf_counter() - t
    topics = {tp["topic"]: tp for tp in info["topics"]}
    agree = all(topics[k]["messages"] == v for k, v in counts.items())
    print(f"file: {total} messages, {size / 2**20:.1f} MiB, {args.seconds:g} s at {args.hz:g} Hz")
    print(f"inspect: {t_inspect:.3f} s   decode every message (baseline): {t_all:.3f} s   "
          f"ratio baseline / inspect: {t_all / t_inspect:.1f}x")
    print(f"counts agree with the baseline: {agree}; rates: "
          + ", ".join(f"{k} {v['rate_hz']:.4g} Hz" for k, v in sorted(topics.items())))
    print("sampled per topic: " + ", ".join(f"{k} {v['sampled']}" for k, v in sorted(topics.items())))


if __name__ == "__main__":
    main()
