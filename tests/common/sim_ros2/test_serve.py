"""``rangeteach sim serve``: the simulated robot publishes a ROS 2 robot's topics until stopped."""

from __future__ import annotations

import signal
import subprocess
import sys
import threading
from functools import partial
from pathlib import Path

import yaml
import zenoh

from common.config import load_config
from common.data.ros.messages import LASER_SCAN, ODOMETRY, RosTypes, dds_type_name, stamp_ns
from common.sim_ros2.cli import SimServeConfig, serve
from common.wire import bus, keys
from tests.hermetic import ZenohLink, endpoint, free_port, hermetic, wait_until

DEPLOY = Path(__file__).resolve().parents[3] / "deploy"


def test_serve_publishes_scans_and_odometry_in_its_namespace_until_stopped(
    zenoh_link: ZenohLink,
) -> None:
    config = SimServeConfig(
        preset="budget-robot", speed=4.0, domain_id=5, namespace="/sim1", zenoh=zenoh_link.listener
    )
    heard: dict[str, list[bytes]] = {"scan": [], "odom": []}
    stop = threading.Event()
    result: list[int] = []
    server = threading.Thread(target=lambda: result.append(serve(config, stop)))
    with bus.open_session(zenoh_link.connector) as session:
        for topic, msgtype in (("scan", LASER_SCAN), ("odom", ODOMETRY)):
            key = keys.ros2_topic(5, f"/sim1/{topic}", dds_type_name(msgtype), "*")
            session.declare_subscriber(key, partial(_keep, heard[topic]))
        server.start()
        assert wait_until(lambda: len(heard["scan"]) >= 5 and len(heard["odom"]) >= 5, 20)
        tokens = [
            str(r.ok.key_expr)
            for r in session.liveliness().get(keys.ros2_liveliness_all(5))
            if r.ok
        ]
        stop.set()
        server.join(10)
    assert result == [0] and not server.is_alive()
    types = RosTypes()
    stamps = [stamp_ns(types.decode(p, LASER_SCAN).header.stamp) for p in heard["scan"]]
    assert stamps == sorted(stamps) and len(set(stamps)) == len(stamps)
    assert len(types.decode(heard["scan"][0], LASER_SCAN).ranges) == 400
    assert any(t.endswith("/NN/%/%sim1/rangeteach_sim_robot") for t in tokens)


def _keep(into: list[bytes], sample: zenoh.Sample) -> None:
    into.append(sample.payload.to_bytes())


def test_the_example_config_spells_out_every_setting() -> None:
    config = load_config(SimServeConfig, path=DEPLOY / "sim-robot.yaml", environ={})
    assert config.zenoh.listen == ("tcp/127.0.0.1:7447",)
    text = (DEPLOY / "sim-robot.yaml").read_text()
    assert all(f"\n{name}:" in text for name in SimServeConfig.model_fields)


def test_rangeteach_sim_serve_is_a_process_that_a_sigterm_stops_cleanly(tmp_path: Path) -> None:
    port = free_port()
    hermetic_settings = {"zenoh": hermetic(listen=(endpoint(port),)).model_dump(mode="json")}
    config = tmp_path / "sim-robot.yaml"
    config.write_text(yaml.safe_dump(hermetic_settings))
    command = [
        sys.executable, "-m", "common.cli", "sim", "serve", "--config", str(config),
        "--preset", "budget-robot", "--speed", "2",
    ]  # fmt: skip
    heard: list[bytes] = []
    with subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.STDOUT) as process:
        try:
            with bus.open_session(hermetic(connect=(endpoint(port),))) as session:
                key = keys.ros2_topic(0, "/scan", dds_type_name(LASER_SCAN), "*")
                session.declare_subscriber(key, partial(_keep, heard))
                assert wait_until(lambda: len(heard) >= 3, 60), process.poll()
            process.send_signal(signal.SIGTERM)
            assert process.wait(30) == 0
        finally:
            process.kill()
        output = process.stdout.read().decode() if process.stdout else ""
    assert "resolved config" in output and "stopped after" in output
