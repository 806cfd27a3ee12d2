"""The one backoff of the services' retries: each wait twice the last, up to a cap."""

from __future__ import annotations

import math


def doubling_wait(first_s: float, failures: int, cap_s: float = math.inf) -> float:
    """The wait after ``failures`` (>= 1) failures in a row: ``first_s``, twice that, four
    times, ..., at most ``cap_s``."""
    if failures < 1:
        raise ValueError(f"failures must be >= 1, got {failures}")
    return min(cap_s, first_s * 2 ** (failures - 1))
