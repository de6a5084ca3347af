#!/bin/bash
# One point of a paper sweep per Slurm array task (jobs/paper/README.md): task K runs
#   python jobs/paper/DRIVER.py ARGS --point K
# Submit with jobs/slurm/submit_sweep.sh DRIVER ARGS (it sets --array, the numba warm-up
# job before and the report job after). Without an array task id (the report job) the
# driver runs with ARGS as they are, e.g. ARGS ending in --report-only. With the single
# argument --warm it fills the numba cache (python -c "import mpigran.warm as w; w.warm()")
# and exits: the job submit_sweep.sh runs on a compute node before the array.
#
# Install mpigran once (serial points need no MPI; the mpich extra is not needed):
#   module load python                  (or your site's modules)
#   python -m venv ~/mpigran-env && . ~/mpigran-env/bin/activate
#   pip install -e ".[test]"
# MPIGRAN_ENV names another venv; MODULES="python/3.11 hdf5" are loaded first if set (if
# `module` is unknown in your site's batch jobs, make the first line #!/bin/bash -l).
#
# Time limit: 120 s before it Slurm sends TERM to this script (--signal=B:TERM@120),
# which passes it to the driver, which passes it to mpigran: the run writes its checkpoint
# and the driver exits 143; this script then requeues the task (scontrol requeue, at most
# MAX_REQUEUES times), and the requeued task continues the point from its checkpoint.
# Lost nodes: --requeue lets Slurm requeue the task itself; the new attempt takes over the
# point's driver.lock (same array task, another SLURM_RESTART_COUNT).
# Exit status: 0 point finished, 143 stopped by TERM (requeued), 75 another driver holds
# the point, anything else a failure: the point's DIR/POINT/driver.log says why.
#SBATCH --job-name=mpigran-sweep
#SBATCH --ntasks=1
#SBATCH --cpus-per-task=1
#SBATCH --time=04:00:00
#SBATCH --requeue
#SBATCH --open-mode=append
#SBATCH --signal=B:TERM@120
set -uo pipefail
if [ $# -lt 1 ]; then
    echo "usage: sbatch sweep_array.sbatch DRIVER [ARGS...] | --warm" >&2
    exit 2
fi
cd "${SLURM_SUBMIT_DIR:-.}"
if [ -n "${MODULES:-}" ]; then
    # shellcheck disable=SC2086
    module load $MODULES
fi
. "${MPIGRAN_ENV:-$HOME/mpigran-env}/bin/activate" || exit 2
# one core per point: no threads beyond it
export OMP_NUM_THREADS=1 NUMBA_NUM_THREADS=1 OPENBLAS_NUM_THREADS=1 MKL_NUM_THREADS=1
if [ "$1" = --warm ]; then
    exec python -c "import mpigran.warm as w; w.warm()"
fi
driver=${1%.py}; driver=${driver##*/}; shift

args=()
if [ $# -gt 0 ]; then args=("$@"); fi
if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then
    args+=(--point "$SLURM_ARRAY_TASK_ID")
fi
echo "=== $(date -u +%FT%TZ) $(hostname) job ${SLURM_JOB_ID:-?} array ${SLURM_ARRAY_JOB_ID:-}_${SLURM_ARRAY_TASK_ID:-} restart ${SLURM_RESTART_COUNT:-0}: jobs/paper/$driver.py ${args[*]:-}"

# the driver runs in the background so that the TERM trap fires while it runs
stopping=0
python "jobs/paper/$driver.py" ${args[@]+"${args[@]}"} &
pid=$!
trap 'stopping=1; kill -TERM "$pid" 2>/dev/null' TERM
wait "$pid"
rc=$?
# a wait cut short by the trap returns 143 at once: wait for the driver's own status
while [ "$stopping" = 1 ] && kill -0 "$pid" 2>/dev/null; do
    wait "$pid"
    rc=$?
done
trap - TERM

if [ "$rc" = 143 ] && [ -n "${SLURM_JOB_ID:-}" ]; then
    if [ "${SLURM_RESTART_COUNT:-0}" -lt "${MAX_REQUEUES:-20}" ]; then
        task=${SLURM_JOB_ID}
        if [ -n "${SLURM_ARRAY_TASK_ID:-}" ]; then
            task=${SLURM_ARRAY_JOB_ID}_${SLURM_ARRAY_TASK_ID}
        fi
        echo "stopped at the time limit, checkpoint written: requeueing $task"
        scontrol requeue "$task"
    else
        echo "stopped again after ${SLURM_RESTART_COUNT} requeues: not requeued" >&2
    fi
fi
exit "$rc"
