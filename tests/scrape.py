"""Reading a service's operations endpoint in tests: ``/metrics`` samples by name and labels,
and ``/healthz``'s status and body, over real HTTP."""

from __future__ import annotations

import urllib.error
import urllib.request

from prometheus_client.parser import text_string_to_metric_families

Samples = dict[tuple[str, frozenset[tuple[str, str]]], float]


def scrape(address: str | None) -> Samples:
    """Every sample of ``http://address/metrics`` by (name, labels)."""
    assert address is not None, "the service has no metrics endpoint"
    with urllib.request.urlopen(f"http://{address}/metrics", timeout=10) as response:
        text = response.read().decode()
    return {
        (s.name, frozenset(s.labels.items())): s.value
        for family in text_string_to_metric_families(text)
        for s in family.samples
    }


def sample(samples: Samples, name: str, **labels: str) -> float:
    """The value of the sample ``name`` with exactly ``labels`` (KeyError if none)."""
    return samples[(name, frozenset(labels.items()))]


def health(address: str | None) -> tuple[int, str]:
    """The status and body of ``http://address/healthz``."""
    assert address is not None, "the service has no metrics endpoint"
    try:
        with urllib.request.urlopen(f"http://{address}/healthz", timeout=10) as response:
            return response.status, response.read().decode()
    except urllib.error.HTTPError as err:
        return err.code, err.read().decode()
