"""A round's training step as a torchrun job of 2 gloo processes (trainer.round_job)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from common.perception.models import ArchConfig
from common.perception.weights import ScanGeometry, load_weights
from common.sim.scenarios import budget_robot, drow_like
from common.sim.simulation import simulate_frames
from trainer.round_job import train_in_job
from trainer.rounds import RoundConfig, check_processes
from trainer.spool import SpooledFrame, recordings
from trainer.train import TrainConfig, train

STEPS = 4
TRAINER = Path(__file__).with_name("job_parent.py")


@pytest.fixture(scope="module")
def frames() -> list[SpooledFrame]:
    preset = drow_like()
    simulated = simulate_frames(preset, seed=1, seconds=3.0)
    return [SpooledFrame("r1", "b1", seq, preset.rig, f) for seq, f in enumerate(simulated)]


def config_for(out: Path) -> TrainConfig:
    return TrainConfig(
        arch=ArchConfig.of("drow3", dropout=0.0),
        labels="pseudo",
        cutouts_per_scan=16,
        max_steps=STEPS,
        seed=3,
        out=out,
    )


def job_processes(directory: Path) -> list[int]:
    """Processes whose command line names ``directory`` (the job's torchrun and ranks)."""
    found = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            if str(directory).encode() in cmdline.read_bytes():
                found.append(int(cmdline.parent.name))
        except OSError:
            continue  # it ended while we looked
    return found


def test_the_job_trains_as_one_process_does_and_reports_every_step(
    tmp_path: Path, frames: list[SpooledFrame]
) -> None:
    progress: list[tuple[int, int]] = []
    job = train_in_job(
        config_for(tmp_path / "job"),
        frames,
        processes=2,
        threads=1,
        command="test round",
        on_progress=lambda step, steps: progress.append((step, steps)),
    )
    alone = train(config_for(tmp_path / "alone"), recordings(frames), progress=False)
    assert progress == [(step, STEPS) for step in range(1, STEPS + 1)]
    assert [s.step for s in job.history] == [s.step for s in alone.history]
    # The same network, batch and split: the first loss agrees to float precision. Later
    # steps agree as closely as float32 training does with itself (bench/ddp.py measures it).
    assert job.history[0].loss == pytest.approx(alone.history[0].loss, rel=1e-6)
    _, manifest = load_weights(job.model_dir)  # whole and verified, as plain DROW3
    assert manifest.sha256 == job.manifest.sha256
    assert manifest.training["command"] == "test round"
    assert manifest.training["data"] == alone.manifest.training["data"]  # the same frames


def test_data_it_cannot_train_on_fails_with_the_reason(
    tmp_path: Path, frames: list[SpooledFrame]
) -> None:
    other = ScanGeometry.of_lidar(budget_robot().rig.lidar)
    config = config_for(tmp_path / "job").model_copy(update={"scan_geometry": other})
    with pytest.raises(ValueError, match="not of the run's LiDAR"):
        train_in_job(config, frames, processes=2, threads=1)


class StopRequestedError(Exception):
    pass


def test_a_stop_ends_every_process_of_the_job(tmp_path: Path, frames: list[SpooledFrame]) -> None:
    directory = tmp_path / "job"
    started: list[int] = []

    def check_stop() -> None:
        if started:
            raise StopRequestedError

    config = config_for(directory).model_copy(update={"max_steps": 10_000})
    with pytest.raises(StopRequestedError):
        train_in_job(
            config,
            frames,
            processes=2,
            threads=1,
            check_stop=check_stop,
            on_progress=lambda step, steps: started.append(step),
        )
    assert started and started[-1] < 10_000
    assert job_processes(directory) == []
    assert not (directory / "model").exists()


def test_a_job_whose_trainer_is_killed_outright_ends_by_itself(tmp_path: Path) -> None:
    directory = tmp_path / "job"
    with subprocess.Popen(
        [sys.executable, str(TRAINER), str(directory)],
        stdout=subprocess.PIPE,
        env={**os.environ, "PYTHONPATH": str(Path.cwd())},
    ) as trainer:
        assert trainer.stdout is not None
        try:
            assert trainer.stdout.readline() == b"started\n"  # the job is training
            job = set(job_processes(directory)) - {trainer.pid}
            assert len(job) == 3  # torchrun and its two ranks
        finally:
            trainer.send_signal(signal.SIGKILL)  # no handler runs, nothing stops the job
    deadline = time.monotonic() + 120  # a bound on the wait, not a figure: one update
    while job_processes(directory) and time.monotonic() < deadline:
        time.sleep(0.2)
    assert job_processes(directory) == []
    assert not (directory / "model").exists()


@pytest.mark.skipif(torch.cuda.device_count() >= 2, reason="this box has the GPUs")
def test_more_processes_than_gpus_are_refused_and_cpu_processes_share_the_cores() -> None:
    two = RoundConfig(processes=2)
    with pytest.raises(ValueError, match="needs as many GPUs"):
        check_processes(two, "cuda")
    with pytest.raises(ValueError, match="not cuda:1"):
        check_processes(two, "cuda:1")
    check_processes(two, "cpu")
    assert two.threads() == max(1, (os.cpu_count() or 1) // 2)
    assert two.model_copy(update={"threads_per_process": 3}).threads() == 3
