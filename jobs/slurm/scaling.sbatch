#!/bin/bash
# Strong and weak scaling of mpigran on a cluster (docs/SCALING.md): one MPI rank per
# core, strips along x. The bench states come from ../shared/bench (or pass
# --set init.lammps_data=... through scaling/common.py's scene); tile_x makes the large
# ones. Install once without the mpich extra, against the cluster's MPI:
#   module load python openmpi   (or your site's modules)
#   python -m venv ~/mpigran-env && . ~/mpigran-env/bin/activate
#   pip install -e ".[test]"
#SBATCH --job-name=mpigran-scaling
#SBATCH --nodes=4
#SBATCH --ntasks-per-node=32
#SBATCH --time=02:00:00
set -euo pipefail
. ~/mpigran-env/bin/activate
python -c "import mpigran.warm as w; w.warm()"      # compile once, before the ranks start
mkdir -p scaling_out
# strong: 10^6 grains (c316 tiled 10x: strips 3160 wide) on 1..128 ranks
python scaling/strong.py --states c316 --tile 10 --ranks 1 8 32 64 128 --launcher "srun" \
    --out scaling_out/strong.md --plot scaling_out/strong.png
# weak: one c316 copy (10^5 grains, a strip 316 wide) per rank
python scaling/weak.py --state c316 --ranks 1 8 32 64 128 --launcher "srun" \
    --out scaling_out/weak.md --plot scaling_out/weak.png
