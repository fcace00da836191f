"""Benchmark loop_node as deployed: 64-beam (HDL-64-like) simulated scans of the demo city drive
played at 10 Hz into the node running in its own process (loopback, private ROS domain); prints
scan-in -> odometry-out latency (median, p95), scans dropped, and keyframe -> loop latency.

Rerun: .venv/bin/python bench/bench_node.py [--scans 1000] [--columns 1024] [--rate-hz 10] [--descriptor scan_context]
       [--worker inline|thread|process] [--param NAME=VALUE ...]
"""

from __future__ import annotations

import argparse
import signal
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import yaml

from salsa_core.io.stamps import RosTime
from salsa_core.sim import simulate_sequence
from salsa_core.sim.config import sensor_preset, simulation_preset
from salsa_ros.messages import cloud_msg
from salsa_ros.probe import NodeProbe, spawn_loop_node

DOMAIN_ID = 60
STARTUP_S = 120.0
DRAIN_S = 30.0


def _percentiles(values_ms: list[float]) -> str:
    if not values_ms:
        return "n/a"
    v = np.asarray(values_ms)
    return f"median {np.median(v):.1f} ms, p95 {np.percentile(v, 95):.1f} ms, max {v.max():.1f} ms (n={v.size})"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scans", type=int, default=1000, help="scans of the demo drive to play, from its start (default 1000)")
    parser.add_argument("--columns", type=int, default=1024, help="firings per revolution of the 64-beam sensor (default 1024)")
    parser.add_argument("--rate-hz", type=float, default=10.0, help="publishing rate (default 10)")
    parser.add_argument("--descriptor", default="scan_context", choices=("scan_context", "salsa"))
    parser.add_argument("--worker", default=None, choices=("inline", "thread", "process"),
                        help="the node's keyframe worker (default: the node's default)")
    parser.add_argument("--param", action="append", default=[], metavar="NAME=VALUE",
                        help="extra loop_node parameter, e.g. odometry.max_num_threads=1 (repeatable; VALUE is read as YAML)")
    args = parser.parse_args(argv)
    extra = {}
    for item in args.param:
        name, sep, value = item.partition("=")
        if not sep:
            parser.error(f"--param {item!r}: expected NAME=VALUE")
        extra[name] = yaml.safe_load(value)

    t0 = time.perf_counter()
    sensor = sensor_preset("hdl64", columns=args.columns)
    sequence = simulate_sequence(simulation_preset("demo", {"max_scans": args.scans, "sensor": sensor.model_dump()}))
    scans = list(sequence.clouds())
    print(
        f"simulated {len(scans)} scans of ~{int(np.median([len(c) for c in scans]))} points "
        f"({sensor.beams} beams x {sensor.columns}) in {time.perf_counter() - t0:.0f} s"
    )

    log = Path(tempfile.mkdtemp(prefix="bench_node_")) / "node.log"
    with log.open("w") as handle:
        parameters = {"qos_reliability": "reliable", "qos_depth": 100, "descriptor": args.descriptor, "diagnostics_period_s": 1.0}
        if args.worker:
            parameters["worker"] = args.worker
        parameters.update(extra)
        node = spawn_loop_node(
            parameters,
            DOMAIN_ID,
            handle,
        )
    probe = NodeProbe(DOMAIN_ID)
    try:
        if not probe.wait_for_node(STARTUP_S):
            print(f"node did not start; log: {log}")
            return 1
        sent: dict[float, float] = {}
        period = 1.0 / args.rate_hz
        start = time.monotonic() + 0.5
        message = cloud_msg(scans[0])
        for k in range(len(scans)):
            time.sleep(max(0.0, start + k * period - time.monotonic()))
            sent[round(scans[k].stamp, 6)] = time.monotonic()
            probe.publish(message)
            if k + 1 < len(scans):
                message = cloud_msg(scans[k + 1])
        probe.wait_for(lambda: len(probe.odometry) >= len(scans), DRAIN_S)
        time.sleep(2.0)  # a last diagnostics message
        received = {round(RosTime.from_msg(r.msg.header.stamp).seconds, 6): r.at for r in probe.odometry}
        latency = [(received[s] - t) * 1e3 for s, t in sent.items() if s in received]
        diagnostics = probe.latest_diagnostics()
    finally:
        probe.close()
        node.send_signal(signal.SIGINT)
        node.wait(timeout=120)

    print(f"scan-in -> odometry-out (probe publish to probe receive, incl. DDS both ways): {_percentiles(latency)}")
    print(f"scans published {len(sent)}, odometry received {len(received)}, dropped {len(sent) - len(received)}")
    node_side = {k: v for k, v in diagnostics.items() if k.startswith(("scan_to_odometry", "keyframe_to_loop", "stage_ms"))}
    print("node diagnostics (last 200 scans / 100 keyframes): " + ", ".join(f"{k} {v}" for k, v in node_side.items()))
    counters = ("keyframes", "loops_accepted", "loops_rejected", "keyframes_dropped", "keyframes_as_seen", "scans_received", "scans_published", "scans_dropped")
    print("counters: " + ", ".join(f"{k} {diagnostics.get(k, '?')}" for k in counters)
          + ", skipped " + str(sum(int(v) for k, v in diagnostics.items() if k.startswith("skipped_"))))
    print(f"node log: {log}")
    print(
        f"rerun: {sys.executable} bench/bench_node.py --scans {args.scans} --columns {args.columns} "
        f"--rate-hz {args.rate_hz} --descriptor {args.descriptor}" + (f" --worker {args.worker}" if args.worker else "")
        + "".join(f" --param {item}" for item in args.param)
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
