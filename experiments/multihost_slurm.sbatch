#!/bin/bash
# Multi-host EMatch training under SLURM: one `ematch-jax train --multihost` process per GPU, all of them
# one jax.distributed cluster, data parallel over every GPU of the job.
#
#   sbatch experiments/multihost_slurm.sbatch            # 2 nodes x 4 GPUs = 8 processes
#
# JAX finds the cluster itself from srun's SLURM_* variables (coordinator: the job's first node, a port
# derived from the job id; process count SLURM_NTASKS; process id SLURM_PROCID; each process's GPU
# SLURM_LOCALID). To choose the coordinator yourself, uncomment the three exports below instead.
#
# Needs: the same environment on every node (pip install -e . and a CUDA JAX, pip install 'jax[cuda12]') and a
# --workdir and --data on a file system every node sees: each process writes its part of the Orbax
# checkpoints there; only process 0 writes config.json, metrics.jsonl, TensorBoard, export/ and
# summary.json. Rerun the same sbatch to resume. The global batch (--batch-size) must be divisible by
# the number of GPUs; each process loads its own rows of every global batch.
#SBATCH --job-name=ematch-multihost
#SBATCH --nodes=2
#SBATCH --ntasks-per-node=4          # one task per GPU
#SBATCH --gpus-per-node=4
#SBATCH --cpus-per-task=8            # data loading (voxelisation) runs on the CPU
#SBATCH --time=48:00:00
#SBATCH --output=%x-%j.out

set -euo pipefail

DATA=${DATA:-/shared/DSEC}
WORKDIR=${WORKDIR:-/shared/runs/unified_s1}

# Explicit cluster settings (optional; without them JAX reads SLURM's):
# export JAX_COORDINATOR_ADDRESS="$(scontrol show hostnames "$SLURM_JOB_NODELIST" | head -n 1):12355"
# export JAX_NUM_PROCESSES="$SLURM_NTASKS"
# export JAX_PROCESS_ID is per task, so set it inside srun:  srun bash -c 'JAX_PROCESS_ID=$SLURM_PROCID exec ...'

# --coordinator-timeout: how long a process waits for the others to join (nodes can start minutes
# apart); after it, it exits with one line naming the coordinator's address instead of hanging.
srun --kill-on-bad-exit=1 ematch-jax train --multihost --coordinator-timeout 600 \
    --data "$DATA" --task unified --recipe paper-stage1 --batch-size 8 --workdir "$WORKDIR" --no-progress
