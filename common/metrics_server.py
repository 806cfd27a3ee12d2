"""A service's HTTP endpoint for operations: Prometheus metrics and a health check.

``GET /metrics`` is the service's own ``CollectorRegistry`` in Prometheus' text format
(never the process-global default registry: several services share a test process, and
what each counts must not leak into another's scrape). ``GET /healthz`` is 200 ``ok`` while
the service's health check finds nothing wrong, else 503 with one problem per line (a worker
thread that died, an ingest that stopped turning), for a supervisor's or a load balancer's
probe. The endpoint is read-only and unauthenticated: ``MetricsConfig.listen`` defaults to
off, and the deploy examples put it on loopback.

Requests are served by a thread per request (``ThreadingWSGIServer``) in the background; a
scrape only reads the service's counters, so it never waits on the service's work.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Callable, Iterable, Iterator, Mapping
from socketserver import ThreadingMixIn
from typing import Any
from wsgiref.simple_server import WSGIRequestHandler, WSGIServer, make_server

from prometheus_client import CollectorRegistry, make_wsgi_app
from prometheus_client.metrics_core import (
    CounterMetricFamily,
    GaugeMetricFamily,
    InfoMetricFamily,
    Metric,
)
from prometheus_client.registry import Collector
from pydantic import BaseModel, ConfigDict, Field

_log = logging.getLogger(__name__)

HealthCheck = Callable[[], list[str]]  # the service's problems now; none: healthy
StartResponse = Callable[[str, list[tuple[str, str]]], Any]


class MetricsConfig(BaseModel):
    """Where a service serves ``/metrics`` and ``/healthz``, and when it calls itself stuck."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    listen: str | None = Field(
        default=None,
        pattern=r"^(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9.\-]+):[0-9]{1,5}$",
        description="HOST:PORT of the HTTP endpoint (e.g. 127.0.0.1:9464; port 0: any free "
        "one); None: none. Unauthenticated: keep it on loopback or a closed network",
    )
    stuck_after_s: float = Field(
        default=60.0,
        gt=0.0,
        description="a worker loop that has not turned for this long makes /healthz 503",
    )


def split_listen(listen: str) -> tuple[str, int]:
    """``"127.0.0.1:9464"`` -> ``("127.0.0.1", 9464)``; ``"[::1]:0"`` -> ``("::1", 0)``;
    ValueError for a port out of range."""
    host, _, port_text = listen.rpartition(":")
    port = int(port_text)
    if not 0 <= port <= 65535:
        raise ValueError(f"port {port} of {listen!r} is out of range")
    return host.strip("[]"), port


def health_response(problems: list[str]) -> tuple[str, bytes]:
    """The HTTP status and body of ``/healthz`` for these problems."""
    if not problems:
        return "200 OK", b"ok\n"
    return "503 Service Unavailable", "".join(f"{p}\n" for p in problems).encode()


class _ThreadingWSGIServer(ThreadingMixIn, WSGIServer):
    """A thread per request, so that one slow scraper never blocks the probe."""

    daemon_threads = True


class _ThreadingWSGIServer6(_ThreadingWSGIServer):
    address_family = socket.AF_INET6


class _QuietHandler(WSGIRequestHandler):
    """Requests go to the debug log, not to stderr: a scrape every 15 s is no news."""

    def log_message(self, format: str, *args: Any) -> None:
        _log.debug("%s %s", self.address_string(), format % args)


class MetricsServer:
    """``/metrics`` of ``registry`` and ``/healthz`` of ``health`` on ``listen``, in a
    background thread until ``close``. OSError if the address cannot be bound."""

    def __init__(self, listen: str, registry: CollectorRegistry, health: HealthCheck) -> None:
        self._metrics = make_wsgi_app(registry)
        self._health = health
        host, port = split_listen(listen)
        # wsgiref's server is IPv4 unless its class says otherwise.
        server_class = _ThreadingWSGIServer6 if ":" in host else _ThreadingWSGIServer
        self._server = make_server(
            host, port, self._app, server_class=server_class, handler_class=_QuietHandler
        )
        self._thread = threading.Thread(
            target=self._server.serve_forever, name="metrics-http", daemon=True
        )
        self._thread.start()
        _log.info("metrics on http://%s/metrics, health on /healthz", self.address)

    @property
    def address(self) -> str:
        """HOST:PORT actually bound (the port chosen when ``listen`` asked for 0)."""
        bound = self._server.server_address  # (host, port) for AF_INET, 4 items for AF_INET6
        host, port = str(bound[0]), int(bound[1])
        return f"[{host}]:{port}" if ":" in host else f"{host}:{port}"

    def close(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join()

    def _app(self, environ: dict[str, Any], start_response: StartResponse) -> Iterable[bytes]:
        path = environ.get("PATH_INFO", "")
        if path == "/healthz":
            try:
                problems = self._health()
            except Exception as err:  # a health check that fails is itself a problem
                _log.exception("health check failed")
                problems = [f"health check failed: {err!r}"]
            status, body = health_response(problems)
            start_response(status, _text_headers(body))
            return [body]
        if path == "/metrics":
            body_parts: Iterable[bytes] = self._metrics(environ, start_response)
            return body_parts
        body = b"/metrics or /healthz\n"
        start_response("404 Not Found", _text_headers(body))
        return [body]


def _text_headers(body: bytes) -> list[tuple[str, str]]:
    """A fresh list each time: wsgiref adds to the list it is given."""
    return [("Content-Type", "text/plain; charset=utf-8"), ("Content-Length", str(len(body)))]


# ---------------------------------------------------------------- what both services share


def own_registry(collector: Collector) -> CollectorRegistry:
    """A service's own registry (never prometheus_client's global one)."""
    registry = CollectorRegistry()
    registry.register(collector)
    return registry


def identity_metrics(
    prefix: str, what: str, info: Mapping[str, str], started_s: float
) -> Iterator[Metric]:
    """``{prefix}_info`` (who the service is: ``what`` says) and when it started."""
    family = InfoMetricFamily(prefix, what)
    family.add_metric([], dict(info))
    yield family
    yield GaugeMetricFamily(
        f"{prefix}_start_time_seconds", "when the service started (unix time)", started_s
    )


def labelled_counter(name: str, help_text: str, label: str, counts: Mapping[str, int]) -> Metric:
    """One counter family, a series per value of ``label``."""
    counter = CounterMetricFamily(name, help_text, labels=[label])
    for value, n in sorted(counts.items()):
        counter.add_metric([value], n)
    return counter


def thread_problems(deaths: Mapping[str, str], stopping: bool) -> list[str]:
    """The health problems of any service: its worker threads that died (thread -> error),
    and a stop under way."""
    problems = [f"thread {thread} died: {error}" for thread, error in sorted(deaths.items())]
    if stopping:
        problems.append("stopping")
    return problems
