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
from sweeplib import Point, common_args, fmt, main_common, nu_label, run_points  # noqa: E402,F401

SCENE = "cvbc_24x24.toml"
NU = (0.78, 0.805, 0.84)
# the stress-velocity panel: below and above nu_c at three more speeds
EXTRA = tuple((nu, v) for nu in (0.78, 0.84) for v in (3e-4, 3e-3, 1e-2))
FULL = {"nu": NU, "velocity": (1e-3,), "extra": EXTRA, "seeds": (1,), "strain": 2.0,
        "snapshot_every": 5000}
REDUCED = {"nu": NU, "velocity": (1e-3,), "extra": (), "seeds": (1,), "strain": 0.25,
           "snapshot_every": 2000}
# Below nu_c a relaxed packing at rest has no contact with the walls, and a rough wall
# sliding past grains it does not touch never stirs them. The paper's gas is agitated:
# below NU_GAS the relaxation stops early, at a kinetic energy per grain of 1e-6
# (speeds ~1e-3, the wall's), so that grains reach the walls and the shear sustains them.
NU_GAS = 0.80
KE_GAS = 1e-6


def points(spec):
    pairs = [(nu, v) for nu in spec["nu"] for v in spec["velocity"]] + list(spec["extra"])
    out = []
    for nu, v in pairs:
        for seed in spec["seeds"]:
            ov = [f"box.solid_fraction={nu}", "contact.mu=0.5", f"grains.seed={seed}",
                  f"stages.2.velocity={v}", f"stages.2.strain={spec['strain']}",
                  "output.contacts=true", f"output.snapshot_every={spec['snapshot_every']}"]
            if nu < NU_GAS:
                ov.append(f"stages.1.ke_threshold={KE_GAS}")
            out.append(Point(name=f"cvbc_nu{nu_label(nu)}_v{fmt(v)}_s{seed}", scene=SCENE,
                             overrides=ov, done="shear_cvbc"))
    return out


def main(argv=None):
    ap = common_args(__doc__.splitlines()[0], "runs/sweep_cvbc")
    ap.add_argument("--nu", type=float, nargs="+", help="solid fractions (override)")
    ap.add_argument("--velocity", type=float, nargs="+",
                    help="shear velocities (override; several give the stress-velocity panel)")
    ap.add_argument("--strain", type=float, help="shear strain per run (override)")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (override)")
    args = ap.parse_args(argv)
    spec = dict(REDUCED if args.reduced else FULL)
    if args.nu:
        spec["nu"] = tuple(args.nu)
        spec["extra"] = ()
    if args.velocity:
        spec["velocity"] = tuple(args.velocity)
    if args.strain:
        spec["strain"] = args.strain
    if args.seeds:
        spec["seeds"] = tuple(args.seeds)
    return main_common(args, points(spec))


if __name__ == "__main__":
    sys.exit(main())
