"""A round's training step as a torchrun job: DDP over ``processes`` processes, while the
service goes on ingesting and answering (``RoundConfig.processes``).

The job's directory holds ``job.json`` (``TrainJob``: the train config and the training
frames' keys in round order) and ``frames/``, the frames as a spool, so that every
process rebuilds exactly the frames the service holds (re-pairing boxes by time from a
recording could pair them differently). The job writes the weights where ``train`` does
(``out/model``), ``history.json`` (every step's losses), ``error.txt`` (a data error, which
fails the round as in-process training's ValueError does) and ``job.log`` (torchrun's and
the processes' output). Progress comes on stdout from rank 0, one
``PROGRESS_PREFIX {"step": n, "steps": m}`` line per update.

Each process runs ``python -m trainer.round_job DIRECTORY``: gloo on the CPU, nccl on
CUDA with process ``LOCAL_RANK`` on GPU ``LOCAL_RANK``. Stopping the service stops the
job (SIGTERM to its process group, then SIGKILL). A trainer killed outright (SIGKILL, the
OOM killer) cannot stop it, but its end closes the pipe of the job's stdout: rank 0's next
progress line fails, and torchrun stops the other processes (within one update; under
systemd the unit's control group goes too).
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import IO, Literal

import torch
import torch.distributed as dist
from pydantic import BaseModel, ConfigDict, Field

from common.atomicfile import replace_file
from common.perception.weights import read_manifest
from common.wire.messages import Keyframe
from trainer.parallel import Replica
from trainer.spool import (
    FrameKey,
    Spool,
    SpoolConfig,
    SpooledFrame,
    read_spool_file,
    recordings,
    spool_files,
)
from trainer.train import MODEL_DIR, ProgressCallback, StepLog, TrainConfig, TrainResult, train

_log = logging.getLogger(__name__)

JOB_FILE = "job.json"
FRAMES_DIR = "frames"
HISTORY_FILE = "history.json"
ERROR_FILE = "error.txt"
LOG_FILE = "job.log"
PROGRESS_PREFIX = "rangeteach-progress"
DATA_ERROR_EXIT = 3
STOP_GRACE_S = 10.0

Backend = Literal["gloo", "nccl"]


class TrainJob(BaseModel):
    """What every process of the job trains."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    config: TrainConfig
    frames: tuple[tuple[str, str, int], ...] = Field(description="(robot, boot, seq), in order")
    command: str = ""


class JobFailedError(RuntimeError):
    """The job ended without weights, for another reason than its data (see job.log)."""


def backend_of(device: str) -> Backend:
    return "nccl" if torch.device(device).type == "cuda" else "gloo"


def write_job(directory: Path, frames: Sequence[SpooledFrame], job: TrainJob) -> None:
    """The job's files in ``directory``: the frames as a spool, then ``job.json``."""
    spool = Spool(directory / FRAMES_DIR, SpoolConfig(memory_frames=1))
    try:
        for f in frames:
            spool.add(Keyframe(f.robot, f.boot, f.seq, f.rig, f.frame))
    finally:
        spool.close()  # finishing the files syncs them
    replace_file(directory / JOB_FILE, job.model_dump_json(indent=1).encode())


def job_frames(directory: Path, keys: Sequence[FrameKey]) -> list[SpooledFrame]:
    """The job's frames, in the order of ``keys``; ValueError if one is missing."""
    held = {f.key: f for path in spool_files(directory / FRAMES_DIR) for f in read_spool_file(path)}
    missing = [key for key in keys if key not in held]
    if missing:
        raise ValueError(f"{len(missing)} of the job's frames are not in its spool: {missing[:3]}")
    return [held[key] for key in keys]


def train_in_job(
    config: TrainConfig,
    frames: Sequence[SpooledFrame],
    *,
    processes: int,
    threads: int,
    command: str = "",
    check_stop: Callable[[], None] = lambda: None,
    on_progress: ProgressCallback | None = None,
    poll_s: float = 0.2,
) -> TrainResult:
    """``train`` on ``frames`` as a torchrun job of ``processes`` processes, writing into
    ``config.out``; ValueError for data it cannot train on, JobFailedError for any other
    failure. ``check_stop`` is called while it runs: whatever it raises stops the job and
    is raised."""
    directory = config.out
    directory.mkdir(parents=True, exist_ok=True)
    job = TrainJob(config=config, frames=tuple(f.key for f in frames), command=command)
    write_job(directory, frames, job)
    code = _launch(directory, processes, threads, check_stop, on_progress, poll_s)
    if code != 0:
        error = directory / ERROR_FILE
        if error.exists():
            raise ValueError(error.read_text())
        raise JobFailedError(
            f"the training job ended with exit status {code}: {_tail(directory / LOG_FILE)}"
        )
    history = [StepLog(*row) for row in json.loads((directory / HISTORY_FILE).read_bytes())]
    model_dir = directory / MODEL_DIR
    return TrainResult(read_manifest(model_dir), model_dir, 0, history)


def _launch(
    directory: Path,
    processes: int,
    threads: int,
    check_stop: Callable[[], None],
    on_progress: ProgressCallback | None,
    poll_s: float,
) -> int:
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        f"--nproc-per-node={processes}",
        "-m",
        "trainer.round_job",
        str(directory),
    ]
    # Each process's torch threads (torchrun would set 1 where it is unset).
    env = {**os.environ, "OMP_NUM_THREADS": str(threads)}
    with (
        (directory / LOG_FILE).open("wb") as log_file,
        subprocess.Popen(  # its own group, so that stopping it stops every rank
            command, stdout=subprocess.PIPE, stderr=log_file, env=env, start_new_session=True
        ) as process,
    ):
        assert process.stdout is not None
        relay = threading.Thread(
            target=_relay_progress, args=(process.stdout, on_progress), daemon=True
        )
        relay.start()
        try:
            while process.poll() is None:
                check_stop()
                time.sleep(poll_s)
        except BaseException:
            _stop(process)
            raise
        finally:
            relay.join(timeout=STOP_GRACE_S)
        return process.returncode


def _relay_progress(stream: IO[bytes], on_progress: ProgressCallback | None) -> None:
    for line in stream:
        text = line.decode(errors="replace").strip()
        if not text.startswith(PROGRESS_PREFIX):
            continue
        try:
            report = json.loads(text.removeprefix(PROGRESS_PREFIX))
            step, steps = int(report["step"]), int(report["steps"])
        except (ValueError, KeyError, TypeError):
            continue
        if on_progress is not None:
            on_progress(step, steps)


def _stop(process: subprocess.Popen[bytes]) -> None:
    """SIGTERM to the job's process group, SIGKILL if it has not ended in the grace time."""
    try:
        os.killpg(process.pid, signal.SIGTERM)
        process.wait(timeout=STOP_GRACE_S)
    except subprocess.TimeoutExpired:
        os.killpg(process.pid, signal.SIGKILL)
        process.wait()
    except ProcessLookupError:
        pass


def _tail(path: Path, lines: int = 20) -> str:
    try:
        return "\n".join(path.read_text(errors="replace").splitlines()[-lines:])
    except OSError as err:
        return f"(no log: {err})"


# ---------------------------------------------------------------- each process


def run_process(directory: Path) -> int:
    """One process of the job (torchrun's environment names its rank); its exit status."""
    job = TrainJob.model_validate_json((directory / JOB_FILE).read_bytes())
    device = job.config.device
    if torch.device(device).type == "cuda":
        device = f"cuda:{int(os.environ['LOCAL_RANK'])}"
        torch.cuda.set_device(device)
    dist.init_process_group(backend_of(device))
    try:
        replica = Replica(dist.get_rank(), dist.get_world_size(), dist.GroupMember.WORLD)
        config = job.config.model_copy(update={"device": device})
        try:
            data = recordings(job_frames(directory, job.frames))
            result = train(
                config,
                data,
                command=job.command,
                progress=False,
                on_progress=_print_progress if replica.leads else None,
                replica=replica,
            )
        except ValueError as err:  # the data: every process meets it before any collective
            if replica.leads:
                replace_file(directory / ERROR_FILE, str(err).encode())
            return DATA_ERROR_EXIT
        if replica.leads:
            history = [list(step) for step in result.history]
            replace_file(directory / HISTORY_FILE, json.dumps(history).encode())
        return 0
    finally:
        dist.destroy_process_group()


def _print_progress(step: int, steps: int) -> None:
    print(PROGRESS_PREFIX, json.dumps({"step": step, "steps": steps}), flush=True)


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m trainer.round_job",
        description="one process of a round's torchrun job (trainer-service starts it)",
    )
    parser.add_argument("directory", type=Path)
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s: %(message)s")
    return run_process(args.directory)


if __name__ == "__main__":
    sys.exit(main())
