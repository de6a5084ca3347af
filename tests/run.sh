#!/usr/bin/env bash
# The whole fast suite: serial tests (3- and 4-rank invariance runs included, launched
# through the project's own mpiexec), then the 2-rank tests under pytest-mpi, the halo through
# shared memory and then by messages.
set -euo pipefail
here=$(cd "$(dirname "$0")/.." && pwd)
cd "$here"
py=${PYTHON:-python}
mpiexec=$(dirname "$(command -v "$py")")/mpiexec
[ -x "$mpiexec" ] || mpiexec=mpiexec
"$py" -m pytest -q "$@"
"$mpiexec" -n 2 "$py" -m pytest -q --with-mpi -p no:cacheprovider tests/mpi
# the halo by messages (as between nodes) instead of shared memory
MPIGRAN_HALO=messages "$mpiexec" -n 2 "$py" -m pytest -q --with-mpi -p no:cacheprovider \
    tests/mpi/test_invariance_2ranks.py tests/mpi/test_migration_2ranks.py
