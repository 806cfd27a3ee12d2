"""ROS 2 over rmw_zenoh: LaserScan in -> PoseArray out, and the CDR codec's cost (issue 11).

    .venv/bin/python -m bench.ros2_latency [--seconds 20] [--rate 15] [--preset jrdb-like]

Part 1, in one process, alternating scan by scan: decoding a LaserScan's CDR into a ``Scan``
and encoding one (rosbags), and a 10-person PoseArray, against rangeteach's own ``ScanMsg``
(the bytes of ``rt/robots/{robot}/scan``) as the baseline.
Part 2: a robot node on one Zenoh session publishes the preset's simulated LaserScans at
``--rate`` Hz with rmw_zenoh's attachment; ``edge-agent``'s agent with the ROS 2 source
runs on a second session over loopback (no cameras, so no box wait) and publishes
PoseArrays; a subscriber beside the robot times each PoseArray from its scan's put. The
detector is a DROW3 of random weights for the preset's LiDAR (``--model DIR`` for another):
its time, not the transport's, sets the latency and how many scans are detected (the agent
detects the newest scan whenever it is free).
"""

from __future__ import annotations

import argparse
import logging
import tempfile
import threading
import time
from collections.abc import Callable
from functools import partial
from pathlib import Path

import numpy as np
import torch
import zenoh

from common.data.frame import Scan
from common.data.ros.detections import pose_array
from common.data.ros.messages import LASER_SCAN, POSE_ARRAY, RosTypes, dds_type_name, stamp_ns
from common.data.ros.scans import laser_scan, scan_from_laser_scan
from common.machine import cpu_features
from common.perception.models import DROW3
from common.perception.models.checkpoints import ArchConfig
from common.perception.weights import ModelInfo, ScanGeometry, save_weights
from common.sim.scenarios import PRESET_NAMES, PresetName, preset
from common.sim.simulation import simulate_frames
from common.wire import bus, keys
from common.wire.bus import ZenohSettings
from common.wire.messages import ScanMsg
from common.wire.rmw_zenoh import RosNode
from edge.agent import EdgeAgent
from edge.config import (
    EdgeConfig,
    LogConfig,
    ProbationConfig,
    Ros2Config,
    Ros2Outputs,
    SourceConfig,
)
from edge.main import open_source, ros_node

PORT = 7461
CODEC_NAMES = ("ros_decode", "ros_encode", "poses", "own_decode", "own_encode")


def codec_costs(scans: list[Scan], repeats: int) -> None:
    types = RosTypes()
    people = np.random.default_rng(0).uniform(-5, 5, (10, 2))  # (10, 2)
    timings: dict[str, list[float]] = {name: [] for name in CODEC_NAMES}
    for i in range(repeats):
        scan = scans[i % len(scans)]
        cdr = types.encode(laser_scan(types, scan), LASER_SCAN)
        own = ScanMsg(scan).encode()
        works: dict[str, Callable[[], object]] = {
            "ros_decode": partial(lambda c: scan_from_laser_scan(types.decode(c, LASER_SCAN)), cdr),
            "ros_encode": partial(lambda s: types.encode(laser_scan(types, s), LASER_SCAN), scan),
            "poses": partial(
                lambda t: types.encode(pose_array(types, t, "laser", people), POSE_ARRAY),
                scan.stamp_ns,
            ),
            "own_decode": partial(ScanMsg.decode, own),
            "own_encode": ScanMsg(scan).encode,
        }
        for name, work in works.items():
            began = time.perf_counter()
            work()
            timings[name].append(time.perf_counter() - began)
    us = {k: 1e6 * float(np.median(v)) for k, v in timings.items()}
    print(f"codec, {len(scans[0].ranges)}-beam scans, median of {repeats} (us):")
    for ros_name, own_name, what in (
        ("ros_decode", "own_decode", "CDR -> Scan"),
        ("ros_encode", "own_encode", "Scan -> CDR"),
    ):
        ros_us, own_us = us[ros_name], us[own_name]
        print(f"  LaserScan {what} {ros_us:7.1f}   ScanMsg {own_us:7.1f}   x{ros_us / own_us:.2f}")
    print(f"  PoseArray of 10 people  {us['poses']:7.1f}")


def random_model(directory: Path, geometry: ScanGeometry) -> Path:
    torch.manual_seed(0)
    info = ModelInfo(arch=ArchConfig.of("drow3"), beam_order="cw", scan_geometry=geometry)
    save_weights(directory, DROW3().eval(), info)
    return directory


def latency(preset_name: PresetName, seconds: float, rate: float, model: Path | None) -> None:
    robot_preset = preset(preset_name)
    lidar = robot_preset.rig.lidar
    scans = [f.scan for f in simulate_frames(robot_preset, 3, min(seconds, 10.0))]
    work = Path(tempfile.mkdtemp(prefix="ros2-latency-"))
    model = model or random_model(work / "model", ScanGeometry.of_lidar(lidar))
    listener = ZenohSettings(
        mode="peer",
        listen=(f"tcp/127.0.0.1:{PORT}",),
        multicast_scouting=False,
        gossip_scouting=False,
        shared_memory=False,
    )
    connector = listener.model_copy(
        update={"listen": ("tcp/127.0.0.1:0",), "connect": (f"tcp/127.0.0.1:{PORT}",)}
    )
    config = EdgeConfig(
        robot="bench",
        source=SourceConfig(kind="ros2"),
        ros2=Ros2Config(mounting_height=lidar.mounting_height, outputs=Ros2Outputs(min_score=0.0)),
        zenoh=connector,
        cache_dir=work / "cache",
        initial_model=model,
        log=LogConfig(directory=None),
        probation=ProbationConfig(enabled=False, watch_scans=0),
    )
    sent: dict[int, float] = {}
    received: dict[int, float] = {}

    def heard(sample: zenoh.Sample) -> None:
        message = types.decode(sample.payload.to_bytes(), POSE_ARRAY)
        received.setdefault(stamp_ns(message.header.stamp), time.perf_counter())

    types = RosTypes()
    with zenoh.open(bus.zenoh_config(listener)) as robot_session:
        robot = RosNode(robot_session, types, domain_id=0, namespace="", name="bench_robot")
        publisher = robot.publisher("scan", LASER_SCAN)
        poses_key = keys.ros2_topic(0, "/people/poses", dds_type_name(POSE_ARRAY), "*")
        subscriber = robot_session.declare_subscriber(poses_key, heard)
        stop = threading.Event()

        def play() -> None:
            start, period, i = time.perf_counter(), 1.0 / rate, 0
            while not stop.is_set() and i < seconds * rate:
                base = scans[i % len(scans)]
                stamp = time.time_ns()
                message = laser_scan(types, base, 1.0 / lidar.rate_hz)
                message.header.stamp.sec, message.header.stamp.nanosec = divmod(stamp, 10**9)
                sent[stamp] = time.perf_counter()
                publisher.publish(message)
                i += 1
                stop.wait(max(0.0, start + i * period - time.perf_counter()))

        player = threading.Thread(target=play, daemon=True)
        player.start()
        with (
            bus.open_session(config.zenoh) as session,
            ros_node(config, session) as node,
            open_source(config.source, node, config.ros2) as source,
            EdgeAgent(config, session, source, node) as agent,
        ):
            player.join()
            time.sleep(1.0)
            stats = agent.stats()
        stop.set()
        subscriber.undeclare()  # type: ignore[no-untyped-call]
        robot.close()
    delays = np.array([1e3 * (received[s] - sent[s]) for s in received if s in sent])
    share = len(delays) / max(len(sent), 1)
    print(
        f"\nLaserScan -> PoseArray over loopback, {lidar.beams} beams, {rate:g} Hz, {seconds:g} s:"
    )
    print(f"  scans published {len(sent)}, PoseArrays out {len(delays)} ({share:.0%} of the scans)")
    p50, p99 = np.percentile(delays, 50), np.percentile(delays, 99)
    print(f"  latency ms p50 {p50:.1f}  p99 {p99:.1f}")
    detector, overhead = stats.detector_ms_p50 or 0.0, stats.loop_overhead_ms_p50 or 0.0
    print(f"  detector p50 {detector:.1f} ms, the agent's loop overhead p50 {overhead:.1f} ms")


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=20.0)
    p.add_argument("--rate", type=float, default=15.0, help="LaserScans per second")
    p.add_argument("--preset", choices=PRESET_NAMES, default="jrdb-like")
    p.add_argument("--model", type=Path, help="weights directory (default: a random DROW3)")
    p.add_argument("--repeats", type=int, default=300)
    args = p.parse_args()
    logging.basicConfig(level=logging.WARNING)
    zenoh.init_log_from_env_or("error")
    torch.set_num_threads(1)
    print(f"CPU: {cpu_features()}")
    scans = [f.scan for f in simulate_frames(preset(args.preset), 1, 2.0)]
    codec_costs(scans, args.repeats)
    latency(args.preset, args.seconds, args.rate, args.model)


if __name__ == "__main__":
    main()
