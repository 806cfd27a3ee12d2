"""A training step split over DDP processes computes the one-process step (trainer.parallel)."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from trainer.parallel import Replica

HELPER = Path(__file__).with_name("ddp_step.py")
REPO = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("batch_size", [0, 1, 2, 5, 8])
@pytest.mark.parametrize("world_size", [1, 2, 3])
def test_the_shards_rows_cover_the_batch_once_in_order(batch_size: int, world_size: int) -> None:
    rows = [Replica(rank, world_size).rows(batch_size) for rank in range(world_size)]
    covered = [i for r in rows for i in range(batch_size)[r]]
    assert covered == list(range(batch_size))
    sizes = [len(range(batch_size)[r]) for r in rows]
    assert max(sizes) - min(sizes) <= 1


def test_a_rank_outside_the_world_is_refused() -> None:
    with pytest.raises(ValueError, match="not in a world of 2"):
        Replica(2, 2)


def ddp_step(out: Path, *options: str) -> dict[str, object]:
    """tests/trainer/ddp_step.py as a 2-process gloo job; what rank 0 wrote."""
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    command = [sys.executable, "-m", "torch.distributed.run", "--standalone"]
    command += ["--nproc-per-node=2", str(HELPER), str(out), *options]
    done = subprocess.run(command, cwd=REPO, env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-3000:]
    result: dict[str, object] = json.loads(out.read_text())
    return result


def test_two_processes_take_the_one_process_mixup_step_to_float64_precision(
    tmp_path: Path,
) -> None:
    # float64, no dropout: what is left is summation order. The batch of 5 splits 3 + 2,
    # so the loss means must weigh the shards by their points, not average them.
    result = ddp_step(tmp_path / "synced.json")
    assert result["keys_match"]  # the synchronised batch norms saved as plain ones
    assert result["alone_losses"] == pytest.approx(result["replica_losses"], rel=1e-12)
    assert isinstance(result["difference"], float) and result["difference"] < 1e-8
    # The comparison catches a wrong split: torch's per-shard batch statistics.
    per_shard = ddp_step(tmp_path / "per-shard.json", "--per-shard-batchnorm")
    assert isinstance(per_shard["difference"], float) and per_shard["difference"] > 1e-4
