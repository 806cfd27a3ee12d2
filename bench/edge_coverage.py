"""How many of the robot's scans the edge detects on in the demo's setting (issue 17).

    .venv/bin/python -m bench.edge_coverage [--seconds 60] [--rounds 2] [--speed 1]
        [--model models/student-drow-like/model] [--edge-config deploy/demo-edge.yaml]

Two ways to run the demo's simulated jrdb-like robot (``--edge-config``: the demo's edge,
by default with the shipped student; ``--model models/drow3-drow-like/model --edge-config
deploy/demo-edge-drow3.yaml`` for DROW3 resting half the time), taking turns, each for
the same wall time:

- ``in-process``: ``edge-agent --source sim``, the simulator inside the edge's process;
- ``ros2``: ``rangeteach sim serve`` as its own process (deploy/demo-sim-robot.yaml) and
  ``edge-agent --source ros2`` reading its topics over Zenoh, as ``make demo`` runs it.

Each run's coverage is counted in the edge's own MCAP run log (scans received, scans
detected); no trainer runs, so these are the edge's figures beside nothing but the robot.
"""

from __future__ import annotations

import argparse
import os
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from common.data.runlog import Coverage, coverage
from common.machine import cpu_features

STUDENT = Path("models/student-drow-like/model")
EDGE_CONFIG = Path("deploy/demo-edge.yaml")


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def edge_command(
    variant: str, logs: Path, cache: Path, robot: str, args: argparse.Namespace
) -> list[str]:
    command = [
        sys.executable, "-m", "edge.main", "--config", str(args.edge_config),
        "--initial-model", str(args.model), "--log-dir", str(logs), "--cache-dir", str(cache),
    ]  # fmt: skip
    speed = args.speed
    if variant == "in-process":
        return [*command, "--source", "sim", "--preset", "jrdb-like", "--seed", "7",
                "--speed", f"{speed:g}"]  # fmt: skip
    return [*command, "--connect", robot]


def run_variant(variant: str, args: argparse.Namespace, work: Path) -> Coverage:
    logs, cache, robot = work / "logs", work / "cache", free_endpoint()
    seconds, speed = args.seconds, args.speed
    env = {**os.environ, "OMP_NUM_THREADS": "1", "RANGETEACH_EDGE_SOURCE__SEQUENCE_SECONDS": "0.5"}
    procs = []
    if variant == "ros2":
        serve = [
            sys.executable, "-m", "common.cli", "sim", "serve", "--config",
            "deploy/demo-sim-robot.yaml", "--speed", f"{speed:g}", "--listen", robot,
        ]  # fmt: skip
        procs.append(
            subprocess.Popen(serve, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        )
    edge = edge_command(variant, logs, cache, robot, args)
    procs.append(
        subprocess.Popen(edge, env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    )
    time.sleep(seconds)
    for proc in reversed(procs):
        proc.send_signal(signal.SIGINT)
    for proc in procs:
        proc.wait(60)
    return coverage(logs)


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--seconds", type=float, default=60.0, help="wall time of each run")
    p.add_argument("--rounds", type=int, default=2, help="turns of each variant")
    p.add_argument("--speed", type=float, default=1.0, help="the simulated robot's x real time")
    p.add_argument("--model", type=Path, default=STUDENT, help="the edge's weights")
    p.add_argument("--edge-config", type=Path, default=EDGE_CONFIG)
    args = p.parse_args()
    print(f"CPU: {cpu_features()}")
    results: dict[str, list[Coverage]] = {"in-process": [], "ros2": []}
    with tempfile.TemporaryDirectory(prefix="edge-coverage-") as scratch:
        for turn in range(args.rounds):
            for variant in results:
                work = Path(scratch) / f"{variant}-{turn}"
                found = run_variant(variant, args, work)
                results[variant].append(found)
                print(f"{variant:>10} run {turn + 1}: detected {found.detected} of {found.scans} "
                      f"scans ({found.rate:.2%})")  # fmt: skip
    base, ros = (pooled(results[v]) for v in ("in-process", "ros2"))
    ratio = ros / base if base else float("nan")
    print(f"coverage: in-process {base:.2%}, ros2 {ros:.2%} (x{ratio:.2f})")


def pooled(runs: list[Coverage]) -> float:
    """Detected over received, over every run of a variant."""
    return sum(c.detected for c in runs) / max(1, sum(c.scans for c in runs))


if __name__ == "__main__":
    main()
