"""A soak on loopback, through each protocol: concurrent clients x requests with malformed and oversized ones
mixed in; every good request answered with the in-process actions, every bad one refused with its reason,
the server alive at the end, resident memory bounded, all within a deadline."""

import pytest

from agra_jax.serving.soak import BAD, soak
from tests.serving.shared import served_policy

CLIENTS, REQUESTS, BAD_FRACTION, DEADLINE_S = 4, 12, 0.3, 240.0


@pytest.mark.parametrize("protocol", ["http", "openpi"])
def test_soak(demo_checkpoint, protocol):
    report = soak(served_policy(demo_checkpoint), protocol, CLIENTS, REQUESTS, BAD_FRACTION, DEADLINE_S)
    assert report["failures"] == [], report["failures"][:5]
    bad_per_client = int(REQUESTS * BAD_FRACTION)
    assert report["good"] == CLIENTS * (REQUESTS - bad_per_client)
    assert sum(report["refused"].values()) == CLIENTS * bad_per_client
    assert sorted(k for k, n in report["refused"].items() if n) == sorted(BAD)  # every kind of bad request
    assert report["alive"] and report["wall_s"] < DEADLINE_S
    assert report["rss_mb"]["after"] - report["rss_mb"]["before"] < 200, report["rss_mb"]
    assert report["latency_batch1"]["p99_ms"] > 0
