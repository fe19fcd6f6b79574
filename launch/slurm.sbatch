#!/usr/bin/env bash
# SLURM: one process per node driving all of its GPUs. JAX auto-detects the SLURM cluster
# (coordinator = first node, process id = SLURM_PROCID), so no extra flags are needed.
# Submit:  sbatch --nodes=4 launch/slurm.sbatch --config=configs/real.py --workdir=/shared/runs/agra
# Needs:   a shared filesystem for --workdir; the venv on every node (AGRA_VENV).
#SBATCH --job-name=agra_jax
#SBATCH --ntasks-per-node=1
#SBATCH --gpus-per-node=8
#SBATCH --cpus-per-task=64
#SBATCH --exclusive
#SBATCH --time=72:00:00
#SBATCH --signal=B:TERM@300
set -euo pipefail
source "${AGRA_VENV:-$HOME/agra_venv}/bin/activate"
export XLA_PYTHON_CLIENT_MEM_FRACTION="${XLA_PYTHON_CLIENT_MEM_FRACTION:-0.92}"
export NCCL_DEBUG="${NCCL_DEBUG:-WARN}"
# The TERM signal (300 s before the time limit) reaches the training process, which checkpoints and exits;
# requeue and the same command resumes from the latest complete checkpoint.
srun --kill-on-bad-exit=1 python -m agra_jax.train "$@"
