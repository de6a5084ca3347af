#!/bin/bash
# A large CFBC run on a cluster: one MPI rank per core, strips along x.
# Install mpigran once without the mpich extra, against the cluster's MPI:
#   module load python openmpi   (or your site's modules)
#   python -m venv ~/mpigran-env && . ~/mpigran-env/bin/activate
#   pip install -e ".[test]"     (mpi4py then builds against the loaded MPI)
#SBATCH --job-name=mpigran-cfbc
#SBATCH --nodes=1
#SBATCH --ntasks=32
#SBATCH --time=24:00:00
#SBATCH --signal=B:TERM@300
set -euo pipefail
. ~/mpigran-env/bin/activate
# each rank compiles nothing: warm the numba cache once on one rank first. The cache
# directory (printed) is named by a hash of the kernel sources, the same for every rank:
# ~/.cache/mpigran/numba-<hash>, or $NUMBA_CACHE_DIR/mpigran-<hash> - on a filesystem
# all nodes see. After a git pull that changes a kernel this compiles into a new one.
python -m mpigran.warm
# The job's log gets a progress line every 10 minutes and each stage's results; from a
# login node, `mpigran status runs/cfbc_256x256_<id>` tells what the run is doing (or
# how it ended, with the command that continues it) while it runs.
out="runs/cfbc_256x256_${SLURM_JOB_ID}"
# five minutes before the time limit Slurm sends TERM: every rank checkpoints and stops
trap 'kill -TERM "$run" 2>/dev/null; wait "$run"' TERM
srun mpigran run jobs/large/cfbc_256x256.toml --out "$out" --progress-every 600 &
run=$!
wait "$run"
# continue a run that hit the time limit (any rank count):
#   srun mpigran run --restart runs/cfbc_256x256_<id>/checkpoint.h5 --progress-every 600
