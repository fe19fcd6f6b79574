#!/usr/bin/env bash
# Cloud TPU VM slice: run the same command on every worker; JAX auto-detects the slice topology.
# Usage: launch/tpu_vm.sh TPU_NAME ZONE <train arguments...>
# Needs: the repo and venv at the same path on all workers (AGRA_DIR, AGRA_VENV), a GCS or NFS workdir.
# Signals: a TPU VM's own preemption/maintenance SIGTERM reaches the training process directly. A SIGTERM or
# SIGINT (Ctrl-C) to this script would only end the local ssh sessions and leave the workers training, so it
# is sent on to each worker's training process (pid in AGRA_PIDFILE): they checkpoint at one step and exit 0.
set -euo pipefail
TPU_NAME="$1"; ZONE="$2"; shift 2
ARGS=$(printf ' %q' "$@")
PIDFILE="${AGRA_PIDFILE:-/tmp/agra_jax_train.pid}"
on_workers() {
  gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone="$ZONE" --worker=all --command "$1"
}
on_workers "cd ${AGRA_DIR:-~/agra_jax} && source ${AGRA_VENV:-~/agra_venv}/bin/activate && echo \$\$ > ${PIDFILE} && exec python -m agra_jax.train${ARGS}" &
run="$!"
forward() {
  echo "tpu_vm.sh: SIG$1: sending SIGTERM to the training process on every worker" >&2
  on_workers "kill -TERM \$(cat ${PIDFILE}) 2>/dev/null || true" || true
}
trap 'forward TERM' TERM
trap 'forward INT' INT
status=""
while [ -z "$status" ]; do
  rc=0
  wait "$run" || rc=$?
  # a trapped signal interrupts wait (status > 128) while the workers still run: wait again
  if [ "$rc" -gt 128 ] && kill -0 "$run" 2>/dev/null; then continue; fi
  status="$rc"
done
exit "$status"
