"""Cloud transport between two processes on this host: Fast DDS defaults vs the packaged profile.

One process publishes HDL-64-sized PointCloud2 messages (62,560 points x 20 bytes, 1.25 MB) at
10 Hz; an echo process answers each with its header; the round trip (publish -> header back) is
timed, first with Fast DDS's built-in transports (a ~0.5 MB shared-memory segment, so clouds go
as fragmented UDP), then with salsa_ros/fastdds_large_data.xml (a 16 MB segment). Loopback only,
a private ROS domain.

Rerun: .venv/bin/python bench/bench_dds.py [--messages 100] [--points 62560]
"""

from __future__ import annotations

import argparse
import array
import os
import subprocess
import sys
import threading
import time

import numpy as np

from salsa_ros.dds_profile import LARGE_DATA_PROFILE, PROFILE_VARIABLES
from salsa_ros.probe import ros_environment

DOMAIN_ID = 61
POINT_STEP = 20
CLOUD_TOPIC = "/bench_dds/cloud"
ECHO_TOPIC = "/bench_dds/echo"


def _qos():
    from rclpy.qos import QoSProfile, ReliabilityPolicy

    return QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)


def echo() -> int:
    """The echo process: publish the header of every cloud back until killed."""
    import rclpy
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    rclpy.init()
    node = Node("bench_dds_echo")
    publisher = node.create_publisher(Header, ECHO_TOPIC, _qos())
    node.create_subscription(PointCloud2, CLOUD_TOPIC, lambda msg: publisher.publish(msg.header), _qos())
    try:
        rclpy.spin(node)
    except BaseException:  # noqa: BLE001: killed by the parent at the end
        pass
    return 0


def measure(messages: int, points: int, rate_hz: float) -> list[float]:
    """Round-trip times (ms) of ``messages`` clouds sent to the echo process."""
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.node import Node
    from sensor_msgs.msg import PointCloud2
    from std_msgs.msg import Header

    rclpy.init()
    node = Node("bench_dds_sender")
    back: dict[str, float] = {}
    node.create_subscription(Header, ECHO_TOPIC, lambda h: back.__setitem__(h.frame_id, time.monotonic()), _qos())
    publisher = node.create_publisher(PointCloud2, CLOUD_TOPIC, _qos())
    executor = SingleThreadedExecutor()
    executor.add_node(node)
    spinner = threading.Thread(target=executor.spin, daemon=True)
    spinner.start()
    deadline = time.monotonic() + 60.0
    while (publisher.get_subscription_count() == 0 or node.count_publishers(ECHO_TOPIC) == 0) and time.monotonic() < deadline:
        time.sleep(0.05)
    time.sleep(1.0)
    msg = PointCloud2(height=1, width=points, point_step=POINT_STEP, row_step=POINT_STEP * points)
    msg.data = array.array("B", bytes(POINT_STEP * points))
    sent = {}
    start = time.monotonic()
    for k in range(messages):
        time.sleep(max(0.0, start + k / rate_hz - time.monotonic()))
        msg.header.frame_id = str(k)
        sent[str(k)] = time.monotonic()
        publisher.publish(msg)
    time.sleep(3.0)
    executor.shutdown()
    spinner.join()
    node.destroy_node()
    rclpy.shutdown()
    return [(back[k] - t) * 1e3 for k, t in sent.items() if k in back]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--messages", type=int, default=100, help="clouds per setting (default 100)")
    parser.add_argument("--points", type=int, default=62560, help="points per cloud, 20 bytes each (default 62560)")
    parser.add_argument("--rate-hz", type=float, default=10.0)
    parser.add_argument("--role", choices=("run", "echo", "send"), default="run", help=argparse.SUPPRESS)
    args = parser.parse_args(argv)
    if args.role == "echo":
        return echo()
    if args.role == "send":
        rtt = measure(args.messages, args.points, args.rate_hz)
        print(f"{len(rtt)} {np.median(rtt) if rtt else float('nan')} {np.percentile(rtt, 95) if rtt else float('nan')}")
        return 0
    print(f"{args.messages} clouds of {args.points * POINT_STEP / 1e6:.2f} MB at {args.rate_hz:g} Hz, round trip to an echo process; "
          f"load average {os.getloadavg()[0]:.1f}")
    for label, profile in (("Fast DDS built-in transports", None), (f"profile {LARGE_DATA_PROFILE.name}", LARGE_DATA_PROFILE)):
        env = ros_environment(DOMAIN_ID)
        for name in PROFILE_VARIABLES:
            env.pop(name, None)
        if profile is not None:
            env[PROFILE_VARIABLES[0]] = str(profile)
        script = [sys.executable, __file__, "--messages", str(args.messages), "--points", str(args.points), "--rate-hz", str(args.rate_hz)]
        echo_process = subprocess.Popen(script + ["--role", "echo"], env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        try:
            out = subprocess.run(script + ["--role", "send"], env=env, capture_output=True, text=True, timeout=300, check=True).stdout.split()
        finally:
            echo_process.terminate()
            echo_process.wait(timeout=30)
        count, median, p95 = int(out[-3]), float(out[-2]), float(out[-1])
        print(f"  {label}: round trip median {median:.1f} ms, p95 {p95:.1f} ms ({count}/{args.messages} answered)")
    print(f"rerun: {sys.executable} bench/bench_dds.py --messages {args.messages} --points {args.points} --rate-hz {args.rate_hz:g}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
