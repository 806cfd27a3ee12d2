"""The services' one backoff."""

from __future__ import annotations

import pytest

from common.backoff import doubling_wait


def test_each_wait_doubles_up_to_the_cap() -> None:
    assert [doubling_wait(0.5, n, 3.0) for n in range(1, 6)] == [0.5, 1.0, 2.0, 3.0, 3.0]
    assert doubling_wait(2.0, 7) == 128.0  # no cap
    with pytest.raises(ValueError, match="failures must be >= 1"):
        doubling_wait(1.0, 0)
