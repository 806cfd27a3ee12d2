"""Fixtures of the trainer's tests."""

from __future__ import annotations

import pytest

from tests.trainer.places import two_places_window
from trainer.spool import SpooledFrame


@pytest.fixture(scope="module")
def two_places() -> list[SpooledFrame]:
    return two_places_window()
