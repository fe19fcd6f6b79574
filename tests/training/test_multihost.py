"""Multi-process start-up: which arguments reach ``jax.distributed.initialize`` (no real cluster)."""

from __future__ import annotations

import jax
import pytest

from agra_jax.training import multihost


@pytest.fixture
def calls(monkeypatch):
    seen: list[tuple[tuple, dict]] = []
    monkeypatch.setattr(jax.distributed, "initialize", lambda *a, **k: seen.append((a, k)))
    # keep this test process's collectives and orbax flags as they are
    monkeypatch.setattr(jax.config, "update", lambda *a, **k: None)
    monkeypatch.setattr(multihost, "_orbax_uses_coordination_barriers", lambda: None)
    for name in ("AGRA_COORDINATOR", "AGRA_NUM_PROCESSES", "AGRA_PROCESS_ID", "AGRA_HEARTBEAT_TIMEOUT_S"):
        monkeypatch.delenv(name, raising=False)
    for name in multihost._CLUSTER_ENV:
        monkeypatch.delenv(name, raising=False)
    return seen


def test_single_process_does_not_initialise(calls):
    assert multihost.initialize() is False
    assert multihost.initialize("127.0.0.1:1", 1, 0) is False
    assert calls == []


def test_explicit_coordinator_and_heartbeat_timeout(calls, monkeypatch):
    assert multihost.initialize("127.0.0.1:1234", 2, 1) is True
    assert calls[-1] == (("127.0.0.1:1234",), {"num_processes": 2, "process_id": 1})
    monkeypatch.setenv("AGRA_HEARTBEAT_TIMEOUT_S", "900")
    monkeypatch.setenv("AGRA_COORDINATOR", "10.0.0.1:99")
    monkeypatch.setenv("AGRA_NUM_PROCESSES", "4")
    monkeypatch.setenv("AGRA_PROCESS_ID", "3")
    assert multihost.initialize() is True
    assert calls[-1] == (("10.0.0.1:99",), {"num_processes": 4, "process_id": 3, "heartbeat_timeout_seconds": 900})


def test_cluster_autodetection_passes_the_heartbeat_timeout(calls, monkeypatch):
    monkeypatch.setenv("SLURM_NTASKS", "8")
    monkeypatch.setenv("AGRA_HEARTBEAT_TIMEOUT_S", "300")
    assert multihost.initialize() is True
    assert calls[-1] == ((), {"heartbeat_timeout_seconds": 300})


def test_bad_input_names_the_variable(calls, monkeypatch):
    with pytest.raises(ValueError, match="--num_processes"):
        multihost.initialize("127.0.0.1:1")
    monkeypatch.setenv("AGRA_HEARTBEAT_TIMEOUT_S", "0")
    with pytest.raises(ValueError, match="AGRA_HEARTBEAT_TIMEOUT_S"):
        multihost.initialize("127.0.0.1:1", 2, 0)
