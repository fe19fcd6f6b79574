#!/usr/bin/env bash
# SLURM: one process per node driving all of its GPUs. JAX auto-detects the SLURM cluster
# (coordinator = first node, process id = SLURM_PROCID), so no extra flags are needed.
# Submit:  sbatch --nodes=4 launch/slurm.sbatch --config=configs/real.py --workdir=/shared/runs/agra
# Needs:   a shared filesystem for --workdir; the venv on every node (AGRA_VENV).
# Preemption: 300 s before the time limit Slurm sends SIGTERM to this batch shell (B:), which forwards it to
# srun (srun passes it to every task): the training processes agree on a step, checkpoint it and exit 0; the
# job is then requeued and the same command resumes from that checkpoint. A task that fails ends the step
# (--kill-on-bad-exit); a dead or stuck peer fails the others within AGRA_HEARTBEAT_TIMEOUT_S (JAX's 100 s)
# or AGRA_STEP_TIMEOUT_S (600 s).
#SBATCH --job-name=agra_jax
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --exclusive
#SBATCH --time=72:00:00
#SBATCH --signal=B:TERM@300
#SBATCH --requeue
#SBATCH --open-mode=append
set -euo pipefail
source "${AGRA_VENV:-$HOME/agra_venv}/bin/activate"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
export NCCL_DEBUG="${NCCL_DEBUG:-WARN}"
srun --kill-on-bad-exit=1 python -m agra_jax.train "$@" &
step="$!"
terminated=0
on_term() {
  terminated=1
  echo "slurm.sbatch: SIGTERM (time limit near or preempted): forwarding it to the training step" >&2
  kill -TERM "$step" 2>/dev/null || true
}
trap on_term TERM
status=""
while [ -z "$status" ]; do
  rc=0
  wait "$step" || rc=$?
  # a trapped signal interrupts wait (status > 128) while the step still runs: wait again
  if [ "$rc" -gt 128 ] && kill -0 "$step" 2>/dev/null; then continue; fi
  status="$rc"
done
if [ "$terminated" -eq 1 ]; then
  echo "slurm.sbatch: the training step exited with code $status; requeueing job ${SLURM_JOB_ID}" >&2
  scontrol requeue "${SLURM_JOB_ID}"
fi
exit "$status"
