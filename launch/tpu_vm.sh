#!/usr/bin/env bash
# Cloud TPU VM slice: run the same command on every worker; JAX auto-detects the slice topology.
# Usage: launch/tpu_vm.sh TPU_NAME ZONE <train arguments...>
# Needs: the repo and venv at the same path on all workers (AGRA_DIR, AGRA_VENV), a GCS or NFS workdir.
set -euo pipefail
TPU_NAME="$1"; ZONE="$2"; shift 2
ARGS=$(printf ' %q' "$@")
gcloud compute tpus tpu-vm ssh "$TPU_NAME" --zone="$ZONE" --worker=all --command \
  "cd ${AGRA_DIR:-~/agra_jax} && source ${AGRA_VENV:-~/agra_venv}/bin/activate && python -m agra_jax.train${ARGS}"
