"""The operations endpoint over real HTTP on 127.0.0.1: a service's own registry on
/metrics, its health on /healthz, and nothing of another service's."""

from __future__ import annotations

import urllib.error
import urllib.request
from contextlib import closing

import pytest
from prometheus_client import CollectorRegistry, Counter
from pydantic import ValidationError

from common.metrics_server import MetricsConfig, MetricsServer, health_response, split_listen


def get(address: str, path: str) -> tuple[int, str]:
    """The status and body of ``GET http://address/path`` (errors included)."""
    try:
        with urllib.request.urlopen(f"http://{address}{path}", timeout=10) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()


def test_metrics_are_the_registrys_and_health_says_what_is_wrong() -> None:
    problems: list[str] = []
    ours, theirs = CollectorRegistry(), CollectorRegistry()
    Counter("ours_total", "in this service's registry", registry=ours).inc(3)
    Counter("theirs_total", "another service's", registry=theirs).inc()
    with closing(MetricsServer("127.0.0.1:0", ours, lambda: problems)) as server:
        assert server.address.startswith("127.0.0.1:") and not server.address.endswith(":0")
        status, body = get(server.address, "/metrics")
        assert status == 200 and "ours_total 3.0" in body and "theirs" not in body
        assert get(server.address, "/healthz") == (200, "ok\n")
        problems += ["thread x died: OSError()", "stopping"]
        assert get(server.address, "/healthz") == (503, "thread x died: OSError()\nstopping\n")
        assert get(server.address, "/elsewhere")[0] == 404


def test_a_health_check_that_raises_is_unhealthy() -> None:
    def broken() -> list[str]:
        raise RuntimeError("no lock")

    with closing(MetricsServer("127.0.0.1:0", CollectorRegistry(), broken)) as server:
        status, body = get(server.address, "/healthz")
    assert status == 503 and "no lock" in body


def test_a_taken_port_fails_the_start() -> None:
    with (
        closing(MetricsServer("127.0.0.1:0", CollectorRegistry(), list)) as first,
        pytest.raises(OSError),
    ):
        MetricsServer(first.address, CollectorRegistry(), list)


def test_listen_addresses() -> None:
    assert split_listen("127.0.0.1:9464") == ("127.0.0.1", 9464)
    assert split_listen("[::1]:0") == ("::1", 0)
    assert health_response([]) == ("200 OK", b"ok\n")
    assert MetricsConfig().listen is None  # off unless configured
    for bad in ("9464", "host", "127.0.0.1:", "127.0.0.1:9464/metrics", "a b:1"):
        with pytest.raises(ValidationError):
            MetricsConfig(listen=bad)
    with pytest.raises(ValueError, match="out of range"):
        split_listen("127.0.0.1:70000")
