"""rmw_zenoh's attachment: what every ROS 2 message carries, or subscribers drop it."""

from __future__ import annotations

import pytest

from common.wire.rmw_zenoh import attachment, parse_attachment


def test_the_attachment_round_trips_and_is_rmw_zenohs_layout() -> None:
    gid = bytes(range(16))
    data = attachment(7, 1_704_067_200_000_000_001, gid)
    assert len(data) == 33 and data[16] == 16 and data[17:] == gid  # <qqB + gid
    assert parse_attachment(data) == (7, 1_704_067_200_000_000_001, gid)
    with pytest.raises(ValueError):
        attachment(1, 0, b"short")
    with pytest.raises(ValueError):
        parse_attachment(data[:-1])
