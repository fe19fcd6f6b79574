"""Multi-process helpers: which arguments reach ``jax.distributed.initialize`` (no real cluster), moving the data
position between process counts, fail-fast exits, and -- with two real processes on loopback -- the stop agreement,
a barrier timeout that names itself and the stall watchdog."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time

import jax
import pytest

from agra_jax.training import multihost
from tests.helpers import xla_flags

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))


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


def _write_states(root, count: int, next_index: int) -> str:
    data = root / "data"
    data.mkdir()
    for i in range(count):
        (data / f"process_{i}-of-{count}.json").write_text(json.dumps({"next_index": next_index}))
    return str(data)


def test_iterator_state_moves_between_process_counts(tmp_path):
    data = _write_states(tmp_path, 2, 12)  # 3 global batches of 2 x 4 rows
    assert multihost.iterator_state_from_other_count(data, 0, 2) is None  # grain's own files
    assert json.loads(multihost.iterator_state_from_other_count(data, 0, 1)) == {"next_index": 24}
    assert json.loads(multihost.iterator_state_from_other_count(data, 3, 4)) == {"next_index": 6}
    with pytest.raises(ValueError, match="not divisible"):
        multihost.iterator_state_from_other_count(data, 0, 5)


def test_iterator_state_of_another_format_is_refused_by_name(tmp_path):
    data = _write_states(tmp_path, 2, 12)
    with open(os.path.join(data, "process_1-of-2.json"), "w") as fh:
        json.dump({"workers": [1, 2]}, fh)
    with pytest.raises(ValueError, match=r"process_1-of-2\.json.*cannot be moved from 2 to 1"):
        multihost.iterator_state_from_other_count(data, 0, 1)


def test_a_single_process_agrees_with_itself():
    assert multihost.any_process_flagged(None, 1) is None
    assert multihost.any_process_flagged("SIGTERM", 2) == "SIGTERM"
    multihost.barrier("alone")  # no-op


def test_fail_fast_exits_at_once_naming_the_activity(monkeypatch, caplog):
    codes = []
    monkeypatch.setattr(multihost, "_client", lambda: object())  # as in a multi-process run

    def exit_now(code):
        codes.append(code)
        raise SystemExit(code)

    monkeypatch.setattr(multihost, "_exit_now", exit_now)
    multihost.set_activity("train step 7 (its collectives wait for every process)")

    def main():
        raise RuntimeError("Gloo AllReduce failed: Connection closed by peer")

    with pytest.raises(SystemExit):
        multihost.fail_fast(main)()
    assert codes == [multihost.EXIT_FAILED]
    assert "failed during train step 7" in caplog.text and "Connection closed by peer" in caplog.text
    monkeypatch.setattr(multihost, "_client", lambda: None)  # single process: the exception propagates
    with pytest.raises(RuntimeError):
        multihost.fail_fast(main)()


def test_step_timeout_is_validated(monkeypatch):
    monkeypatch.setenv("AGRA_STEP_TIMEOUT_S", "0")
    with pytest.raises(ValueError, match="AGRA_STEP_TIMEOUT_S"):
        multihost.step_timeout_s()
    monkeypatch.setenv("AGRA_STEP_TIMEOUT_S", "90")
    assert multihost.step_timeout_s() == 90


# Two real processes on loopback (1 CPU device each, no model): the stop agreement, a barrier that times out
# naming itself, and the stall watchdog ending a process whose peer never arrives.
_PEERS = r"""
import sys, time
from agra_jax.training import multihost
pid, port = int(sys.argv[1]), sys.argv[2]
multihost.initialize(f"127.0.0.1:{port}", 2, pid)
agreed = [multihost.any_process_flagged("SIGTERM" if pid == 1 and check >= 3 else None, check, 60)
          for check in range(1, 5)]
print("agreed", agreed, flush=True)
if pid == 1:
    time.sleep(30)  # stuck: never reaches the barrier nor the next step
try:
    multihost.barrier("after agreement", timeout_s=3)
except multihost.PeerError as err:
    print("peer error:", err, flush=True)
watchdog = multihost.StallWatchdog(2.0, enabled=True)
watchdog.beat("train step 9 (its collectives wait for every process)")
time.sleep(30)
"""


def test_two_processes_agree_time_out_by_name_and_stall_out(tmp_path):
    script = tmp_path / "peers.py"
    script.write_text(_PEERS)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, JAX_PLATFORMS="cpu", XLA_FLAGS=xla_flags(1))
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [REPO, env.get("PYTHONPATH")]))
    logs = [open(tmp_path / f"p{i}.log", "w+") for i in range(2)]
    procs = [
        subprocess.Popen([sys.executable, str(script), str(i), str(port)], env=env, stdout=logs[i], stderr=logs[i])
        for i in range(2)
    ]
    t0 = time.time()
    code0 = procs[0].wait(timeout=120)
    elapsed = time.time() - t0
    procs[1].kill()
    procs[1].wait()
    out = (tmp_path / "p0.log").read_text()
    # SIGTERM on process 1 before check 3: every process stops at check 3
    assert "agreed [None, None, 'SIGTERM (process 1)', 'SIGTERM (process 1)']" in out, out
    assert "barrier 'after agreement'" in out and "(timeout 3 s)" in out, out
    assert code0 == multihost.EXIT_STALLED, out
    assert "train step 9" in out and "has not completed after" in out, out
    assert elapsed < 60, elapsed
