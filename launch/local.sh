#!/usr/bin/env bash
# Multi-process CPU run on this machine (gloo collectives), for testing multi-host code paths.
# Usage: launch/local.sh NUM_PROCESSES DEVICES_PER_PROCESS <train arguments...>
# e.g.   launch/local.sh 2 1 --config=configs/demo.py --workdir=/tmp/run --config.mesh.data=2
# (one CPU device per process, data-parallel: XLA:CPU's gloo collectives between several fake devices of a
# process, and its reduce-scatter, abort or hang now and then: docs/known_issues.md)
# Like `srun --kill-on-bad-exit=1`: the first process to fail fails the job (its exit code); the others get
# AGRA_PEER_GRACE_S (default: the heartbeat timeout + 30 s) to end on their own, then are killed. A SIGTERM or
# SIGINT to this script reaches every training process (SIGTERM: they checkpoint at the same step and exit 0).
set -euo pipefail
if [ "$#" -lt 2 ]; then
  echo "usage: $0 NUM_PROCESSES DEVICES_PER_PROCESS <train arguments...>" >&2
  exit 2
fi
NPROC="$1"; NDEV="$2"; shift 2
PORT="${AGRA_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')}"
PYTHON="${PYTHON:-python}"
# A silent process is declared dead after this long (JAX's default is 100 s); a peer's death inside a
# collective ends the others at once.
export AGRA_HEARTBEAT_TIMEOUT_S="${AGRA_HEARTBEAT_TIMEOUT_S:-60}"
GRACE="${AGRA_PEER_GRACE_S:-$((AGRA_HEARTBEAT_TIMEOUT_S + 30))}"
# Fake devices of one process rendezvous in XLA:CPU's collectives, whose 40 s default a starved but healthy
# run on a loaded machine can exceed (a stalled step is caught by AGRA_STEP_TIMEOUT_S, default 600 s).
CPU_COLLECTIVE_TIMEOUTS="--xla_cpu_collective_timeout_seconds=1800 --xla_cpu_collective_call_terminate_timeout_seconds=1800"
pids=()
for ((i = 0; i < NPROC; i++)); do
  JAX_PLATFORMS=cpu XLA_FLAGS="--xla_force_host_platform_device_count=${NDEV} ${CPU_COLLECTIVE_TIMEOUTS} ${XLA_FLAGS:-}" \
    "$PYTHON" -m agra_jax.train --coordinator="127.0.0.1:${PORT}" --num_processes="$NPROC" --process_id="$i" "$@" \
    > >(sed "s/^/[p$i] /") 2>&1 &
  pids+=("$!")
done
alive=("${pids[@]}")
forward() {  # a signal to the launcher goes to every training process still running
  echo "local.sh: SIG$1: forwarding it to the training processes" >&2
  kill -s "$1" "${alive[@]}" 2>/dev/null || true
}
trap 'forward TERM' TERM
trap 'forward INT' INT
status=0
sleeper=""  # runs for GRACE seconds once a process has failed
while [ "${#alive[@]}" -gt 0 ]; do
  finished=""
  rc=0
  wait -n -p finished "${alive[@]}" ${sleeper:+"$sleeper"} || rc=$?
  if [ -z "${finished:-}" ]; then continue; fi  # a trapped signal interrupted wait: the processes still run
  if [ "$finished" = "$sleeper" ]; then
    echo "local.sh: killing the processes still running ${GRACE} s after the failure" >&2
    kill -KILL "${alive[@]}" 2>/dev/null || true
    sleeper=""
    continue
  fi
  rest=()
  for pid in "${alive[@]}"; do [ "$pid" = "$finished" ] || rest+=("$pid"); done
  alive=("${rest[@]}")
  if [ "$rc" -ne 0 ] && [ "$status" -eq 0 ]; then
    status="$rc"
    for ((i = 0; i < NPROC; i++)); do
      if [ "${pids[$i]}" = "$finished" ]; then echo "local.sh: process $i exited with code $rc" >&2; fi
    done
    if [ "${#alive[@]}" -gt 0 ]; then
      echo "local.sh: the other processes get ${GRACE} s to end (AGRA_PEER_GRACE_S), then are killed" >&2
      sleep "$GRACE" &
      sleeper="$!"
    fi
  fi
done
if [ -n "$sleeper" ]; then kill "$sleeper" 2>/dev/null || true; fi
exit "$status"
