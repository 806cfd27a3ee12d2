"""The candidate a refused round hands on: refused only because the gate could not tell.

A round whose gate found no evidence set credibly worse (every interval reaches up to
``-tolerance``) but could not call the candidate no worse on one has still learnt; starting
the next round from the active version again would throw those updates away, and on a
robot that meets few people every round could end that way. So such a candidate stays in
the trainer's work directory and the next round trains on from it, for as long as the
active version is the one it started from and for at most ``carry_rounds`` rounds in a row.
It is never a version and never reaches a robot: each round's candidate is judged against
the active version on that round's own fresh evidence. A credible loss, a publish, an
operator's change of the active version or the limit discards it.
"""

from __future__ import annotations

import logging
import shutil
from dataclasses import dataclass
from pathlib import Path

from pydantic import BaseModel, ConfigDict, Field, ValidationError

from common.atomicfile import replace_file
from common.perception.weights import WeightsError, load_weights
from trainer.gate import Verdict

_log = logging.getLogger(__name__)

STATE_FILE = "carry.json"
MODEL_DIR = "model"


class CarryState(BaseModel):
    """What the carried candidate is: the version its rounds started from, and them."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    active: int = Field(ge=1, description="the active version its first round started from")
    rounds: int = Field(ge=1, description="refused rounds in a row it carries")
    steps: int = Field(ge=0, description="their updates")
    reasons: tuple[str, ...] = Field(description="their verdicts, oldest first")


@dataclass(frozen=True)
class Carried:
    state: CarryState
    model_dir: Path


def next_carry(
    previous: CarryState | None, verdict: Verdict, parent: int, steps: int, limit: int
) -> CarryState | None:
    """What the next round starts from after a round from ``parent`` (and ``previous``)
    ended with ``verdict`` after ``steps`` updates: a carry, or None for the active version."""
    if verdict.passed or not verdict.unsure:
        return None
    if previous is not None and previous.active != parent:
        previous = None
    rounds = 1 + (previous.rounds if previous else 0)
    if rounds > limit:
        return None
    return CarryState(
        active=parent,
        rounds=rounds,
        steps=steps + (previous.steps if previous else 0),
        reasons=(*(previous.reasons if previous else ()), verdict.reason),
    )


class CarryStore:
    """One channel's carried candidate on disk: ``DIRECTORY/model`` and ``carry.json``."""

    def __init__(self, directory: Path) -> None:
        self.directory = Path(directory)

    def load(self, active: int) -> Carried | None:
        """The carry if it started from ``active`` and its weights load; otherwise None,
        and a carry that is stale or broken is discarded (and logged)."""
        state_file = self.directory / STATE_FILE
        if not state_file.exists():
            return None
        model_dir = self.directory / MODEL_DIR
        try:
            state = CarryState.model_validate_json(state_file.read_bytes())
            load_weights(model_dir)
        except (OSError, ValidationError, WeightsError) as err:
            _log.warning("carried candidate in %s discarded: %s", self.directory, err)
            self.discard()
            return None
        if state.active != active:
            _log.info(
                "carried candidate discarded: it started from version %d, active is %d",
                state.active,
                active,
            )
            self.discard()
            return None
        return Carried(state, model_dir)

    def keep(self, model_dir: Path, state: CarryState) -> None:
        """Carry the weights directory ``model_dir`` (moved) under ``state``."""
        self.directory.mkdir(parents=True, exist_ok=True)
        (self.directory / STATE_FILE).unlink(missing_ok=True)  # no state: no carry
        shutil.rmtree(self.directory / MODEL_DIR, ignore_errors=True)
        shutil.move(str(model_dir), self.directory / MODEL_DIR)
        replace_file(self.directory / STATE_FILE, state.model_dump_json().encode())

    def discard(self) -> None:
        shutil.rmtree(self.directory, ignore_errors=True)
