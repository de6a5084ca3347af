"""The paper's CVBC shear (Figures 1 and 3): 24x24 grains, mu = 0.5, compacted and relaxed
at nu below, near and above nu_c, then sheared at v = 1e-3 with h fixed; snapshots carry
the contact forces for the force-chain pictures. Then the report (series, spectra, Fig. 1).

    nice -n 19 python jobs/paper/sweep_cvbc.py --reduced --out runs/cvbc_reduced
    nice -n 19 python jobs/paper/sweep_cvbc.py --out runs/cvbc      # strain 2 each

Resumable: finished points (a /results/<i>_shear_cvbc group) are skipped, interrupted
ones continue from their checkpoint.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sweeplib import Point, common_args, fmt, main_common, run_points  # noqa: E402,F401

SCENE = "cvbc_24x24.toml"
NU = (0.78, 0.805, 0.84)
FULL = {"nu": NU, "velocity": (1e-3,), "seeds": (1,), "strain": 2.0, "snapshot_every": 5000}
REDUCED = {"nu": NU, "velocity": (1e-3,), "seeds": (1,), "strain": 0.25,
           "snapshot_every": 2000}


def points(spec):
    return [Point(name=f"cvbc_nu{nu:.3f}_v{fmt(v)}_s{seed}", scene=SCENE,
                  overrides=[f"box.solid_fraction={nu}", "contact.mu=0.5",
                             f"grains.seed={seed}", f"stages.2.velocity={v}",
                             f"stages.2.strain={spec['strain']}", "output.contacts=true",
                             f"output.snapshot_every={spec['snapshot_every']}"],
                  done="shear_cvbc")
            for nu in spec["nu"] for v in spec["velocity"] for seed in spec["seeds"]]


def main(argv=None):
    ap = common_args(__doc__.splitlines()[0], "runs/sweep_cvbc")
    ap.add_argument("--nu", type=float, nargs="+", help="solid fractions (override)")
    ap.add_argument("--velocity", type=float, nargs="+",
                    help="shear velocities (override; several give the stress-velocity panel)")
    ap.add_argument("--strain", type=float, help="shear strain per run (override)")
    args = ap.parse_args(argv)
    spec = dict(REDUCED if args.reduced else FULL)
    if args.nu:
        spec["nu"] = tuple(args.nu)
    if args.velocity:
        spec["velocity"] = tuple(args.velocity)
    if args.strain:
        spec["strain"] = args.strain
    return main_common(args, points(spec))


if __name__ == "__main__":
    sys.exit(main())
