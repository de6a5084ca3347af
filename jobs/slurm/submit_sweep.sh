#!/bin/bash
# Submit a paper sweep as a Slurm job array, one point per task, then its report:
#   jobs/slurm/submit_sweep.sh DRIVER [ARGS...]
#   jobs/slurm/submit_sweep.sh sweep_static --out runs/static
#   MAXPAR=64 SBATCH_TIMELIMIT=01:00:00 jobs/slurm/submit_sweep.sh sweep_cfbc --out runs/cfbc --seeds 1 2
# Run it from the repository root with mpigran's venv active (it runs the driver once,
# with --count, to size the array). Three jobs:
#   1. the numba cache warm-up on a compute node (sweep_array.sbatch --warm: python -c
#      "import mpigran.warm as w; w.warm()"), so that the array's tasks load compiled
#      kernels instead of each compiling them (WARM=0: none, the cache is warm already);
#   2. the array jobs/slurm/sweep_array.sbatch DRIVER ARGS, --array=0-(N-1)%MAXPAR
#      (MAXPAR tasks at once, default 32), after the warm-up;
#   3. DRIVER ARGS --report-only, --dependency=afterany on the array: the report of
#      whatever finished (it prints "report: K of N points finished").
# Resubmitting: the same command again. Finished points exit at once, interrupted ones
# continue from their checkpoints, points still held by a running task (a fresh
# driver.lock heartbeat) exit 75. One point by hand:
#   sbatch --array=K jobs/slurm/sweep_array.sbatch DRIVER ARGS
# Site settings: sbatch's own variables (SBATCH_ACCOUNT, SBATCH_PARTITION,
# SBATCH_TIMELIMIT, ...) apply to all three jobs; MPIGRAN_ENV and MODULES reach the jobs
# through the environment (sweep_array.sbatch). Slurm logs go to LOGDIR (default
# runs/slurm); each point's own log is DIR/POINT/driver.log.
set -euo pipefail
if [ $# -lt 1 ]; then
    echo "usage: $0 DRIVER [ARGS...]   (DRIVER: sweep_static, sweep_cvbc or sweep_cfbc)" >&2
    exit 2
fi
here=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
driver=${1%.py}; driver=${driver##*/}; shift
if [ ! -f "jobs/paper/$driver.py" ]; then
    echo "$0: no jobs/paper/$driver.py here: run from the repository root" >&2
    exit 2
fi
maxpar=${MAXPAR:-32}
logdir=${LOGDIR:-runs/slurm}
mkdir -p "$logdir"

n=$(python "jobs/paper/$driver.py" "$@" --count)
if ! [ "$n" -gt 0 ] 2>/dev/null; then
    echo "$0: the sweep has no points (--count printed '$n')" >&2
    exit 2
fi

after=()
if [ "${WARM:-1}" != 0 ]; then
    warm=$(sbatch --parsable --job-name="mpigran-warm" --ntasks=1 --time=00:30:00 \
        --output="$logdir/%x-%j.out" "$here/sweep_array.sbatch" --warm)
    warm=${warm%%;*}
    after=(--dependency="afterok:$warm")
    echo "numba warm-up: job $warm"
fi

array=$(sbatch --parsable --job-name="mpigran-$driver" --array="0-$((n - 1))%$maxpar" \
    ${after[@]+"${after[@]}"} --output="$logdir/%x-%A_%a.out" \
    "$here/sweep_array.sbatch" "$driver" "$@")
array=${array%%;*}
echo "points: array job $array, $n tasks (0-$((n - 1)), $maxpar at once)"

report=$(sbatch --parsable --job-name="mpigran-$driver-report" --ntasks=1 \
    --dependency="afterany:$array" --output="$logdir/%x-%j.out" \
    "$here/sweep_array.sbatch" "$driver" "$@" --report-only)
report=${report%%;*}
echo "report: job $report, after array job $array"
