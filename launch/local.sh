#!/usr/bin/env bash
# Multi-process CPU run on this machine (gloo collectives), for testing multi-host code paths.
# Usage: launch/local.sh NUM_PROCESSES DEVICES_PER_PROCESS <train arguments...>
# e.g.   launch/local.sh 2 4 --config=configs/demo.py --workdir=/tmp/run --config.mesh.fsdp=4
set -euo pipefail
if [ "$#" -lt 2 ]; then
  echo "usage: $0 NUM_PROCESSES DEVICES_PER_PROCESS <train arguments...>" >&2
  exit 2
fi
NPROC="$1"; NDEV="$2"; shift 2
PORT="${AGRA_PORT:-$(python3 -c 'import socket; s=socket.socket(); s.bind(("127.0.0.1",0)); print(s.getsockname()[1])')}"
PYTHON="${PYTHON:-python}"
CPU_COLLECTIVE_TIMEOUTS="--xla_cpu_collective_timeout_seconds=1800 --xla_cpu_collective_call_terminate_timeout_seconds=1800"
pids=()
for ((i = 0; i < NPROC; i++)); do
  # Long collective and heartbeat timeouts: on a loaded machine a peer (process or fake device) may lag
  # by minutes.
  AGRA_HEARTBEAT_TIMEOUT_S="${AGRA_HEARTBEAT_TIMEOUT_S:-900}" JAX_PLATFORMS=cpu XLA_FLAGS="--xla_force_host_platform_device_count=${NDEV} ${CPU_COLLECTIVE_TIMEOUTS} ${XLA_FLAGS:-}" \
    "$PYTHON" -m agra_jax.train --coordinator="127.0.0.1:${PORT}" --num_processes="$NPROC" --process_id="$i" "$@" \
    > >(sed "s/^/[p$i] /") 2>&1 &
  pids+=("$!")
done
status=0
for pid in "${pids[@]}"; do
  wait "$pid" || status=$?
done
exit "$status"
