"""The paper's CFBC shear (Figure 4): 24x24 grains relaxed at nu = 0.84, then sheared under
an applied normal stress N; the layer finds its own steady solid fraction. mu = 0.5 at
v = 1e-4 and 1e-3 for N = 1e-6 .. 1e-2, and frictionless grains at v = 1e-4, N = 1e-4.
Then the report (<nu> and <Z> against N).

    nice -n 19 python jobs/paper/sweep_cfbc.py --reduced --out runs/cfbc_reduced
    nice -n 19 python jobs/paper/sweep_cfbc.py --out runs/cfbc      # strain 1 each: hours
    # a subset, longer: the self-organised plateau at v = 1e-4
    python jobs/paper/sweep_cfbc.py --mu 0.5 --velocity 1e-4 --normal-stress 1e-6 1e-5 \
        1e-4 1e-3 --strain 3 --seeds 1 2 --out runs/cfbc_long

Resumable: finished points (a /results/<i>_shear_cfbc group) are skipped, interrupted
ones continue from their checkpoint.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sweeplib import Point, common_args, fmt, main_common, run_points  # noqa: E402,F401

SCENE = "cfbc_24x24.toml"
N_ALL = (1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
# (mu, v, N, strain)
FULL = [(0.5, 1e-4, n, 1.0) for n in N_ALL] + [(0.5, 1e-3, n, 1.0) for n in N_ALL] + \
       [(0.0, 1e-4, 1e-4, 1.0)]
# short strains: the layer has not reached its steady state; this checks the plumbing
REDUCED = [(0.5, 1e-4, 1e-3, 0.02), (0.5, 1e-3, 1e-5, 0.2), (0.5, 1e-3, 1e-3, 0.2),
           (0.5, 1e-3, 1e-2, 0.2), (0.0, 1e-4, 1e-4, 0.02)]


# the layer is prepared at nu = 0.84, where it pushes on the wall with N ~ 1e-2: the
# applied stress is ramped down (or up) to N over the first tenth of the stage (SPEC §7:
# a wall released far from balance is launched), and the steady state is read over the
# second half
RAMP_FRACTION = 0.1
H = 24.0


def points(spec, seed=1):
    return [Point(name=f"cfbc_mu{fmt(mu)}_v{fmt(v)}_N{fmt(n)}_s{seed}", scene=SCENE,
                  overrides=[f"contact.mu={mu}", f"grains.seed={seed}",
                             f"stages.2.velocity={v}", f"stages.2.normal_stress={n}",
                             f"stages.2.strain={strain}",
                             f"stages.2.ramp_time={RAMP_FRACTION * strain * H / v:.6g}"],
                  done="shear_cfbc")
            for mu, v, n, strain in spec]


def main(argv=None):
    ap = common_args(__doc__.splitlines()[0], "runs/sweep_cfbc")
    ap.add_argument("--strain", type=float, help="shear strain per run (override)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--mu", type=float, nargs="+", help="only these friction coefficients")
    ap.add_argument("--velocity", type=float, nargs="+", help="only these wall velocities")
    ap.add_argument("--normal-stress", type=float, nargs="+", help="only these N")
    args = ap.parse_args(argv)
    spec = REDUCED if args.reduced else FULL
    if args.strain:
        spec = [(mu, v, n, args.strain) for mu, v, n, _ in spec]
    for k, col in (("mu", 0), ("velocity", 1), ("normal_stress", 2)):
        keep = getattr(args, k)
        if keep:
            spec = [p for p in spec if any(abs(p[col] - x) <= 1e-12 * abs(x) for x in keep)]
    return main_common(args, [p for seed in args.seeds for p in points(spec, seed)])


if __name__ == "__main__":
    sys.exit(main())
