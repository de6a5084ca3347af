"""The paper's static sweep (Figure 2): compact -> relax -> step strain at each solid
fraction, for mu = 0 and 0.5, 12x12 and 24x24 grains, several seeds; then the report
(Z, N, G against nu with the power-law and jump fits of nu_c and alpha).

    nice -n 19 python jobs/paper/sweep_static.py --reduced --out runs/static_reduced
    nice -n 19 python jobs/paper/sweep_static.py --out runs/static          # hours

Resumable: points whose run.h5 has a /results/<i>_step_strain group are skipped.

Each point uses the scene's end rules: relax stops at the default kinetic energy per
grain (1e-14, SPEC §7); each held-wall phase of step_strain stops when that kinetic energy
test holds and the wall stress has stopped drifting (SPEC §8), which makes G right at the
default threshold. ``--ke-threshold E`` overrides the threshold of both relaxations
(``stages.1`` and ``stages.2``) for explicit use, e.g. 1e-20, which this sweep needed while
step_strain ended on kinetic energy alone (the residual shear stress of a relaxed
frictionless packing at 1e-14, ~4e-7, exceeded the step's own G eps ~ 3e-7 at eps = 1e-5).

``--max-steps N`` caps relax and each step-strain phase at N steps instead of the scene's
500k (part of the point's scene, so of its ledger hash). Near the jump the relaxation
grows faster than L (docs/RESULTS.md, "Larger systems"): the 192x192 and the frictionless
96x96 points use 4000000.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sweeplib import Point, common_args, fmt, main_common, nu_label, run_points  # noqa: E402,F401

SCENE = "static_12x12.toml"

FULL = {
    # the paper's range 0.75..0.96, with half steps where the two transitions lie
    "nu": sorted({round(0.75 + 0.01 * k, 3) for k in range(22)} |
                 {0.795, 0.805, 0.815, 0.825, 0.835, 0.845}),
    "mu": (0.0, 0.5),
    "n_side": (12, 24),
    "seeds": (1, 2, 3, 4, 5),
}
REDUCED = {
    "nu": (0.78, 0.80, 0.82, 0.84, 0.86, 0.90),
    "mu": (0.0, 0.5),
    "n_side": (12,),
    "seeds": (1, 2),
}


def point(nu, mu, n_side, seed, ke_threshold=None, max_steps=None):
    """One static point; ``ke_threshold`` (None: the scene's) ends both relaxations;
    ``max_steps`` (None: the scene's 500k) caps each of them."""
    ke = [] if ke_threshold is None else [f"stages.1.ke_threshold={ke_threshold}",
                                          f"stages.2.ke_threshold={ke_threshold}"]
    if max_steps is not None:
        ke += [f"stages.1.max_steps={max_steps}", f"stages.2.max_steps={max_steps}"]
    return Point(name=f"n{n_side}_mu{fmt(mu)}_nu{nu_label(nu)}_s{seed}", scene=SCENE,
                 overrides=[f"grains.n_side={n_side}", f"grains.seed={seed}",
                            f"contact.mu={mu}", f"box.solid_fraction={nu}", *ke],
                 done="step_strain")


def points(spec, ke_threshold=None, max_steps=None):
    # big boxes first, so the pool does not end on one long run
    return [point(nu, mu, n, s, ke_threshold, max_steps) for n in sorted(spec["n_side"], reverse=True)
            for mu in spec["mu"] for nu in spec["nu"] for s in spec["seeds"]]


def main(argv=None):
    ap = common_args(__doc__.splitlines()[0], "runs/sweep_static")
    ap.add_argument("--nu", type=float, nargs="+", help="solid fractions (override)")
    ap.add_argument("--mu", type=float, nargs="+", help="friction coefficients (override)")
    ap.add_argument("--n-side", type=int, nargs="+", help="box sizes (override)")
    ap.add_argument("--seeds", type=int, nargs="+", help="seeds (override)")
    ap.add_argument("--ke-threshold", type=float, default=None,
                    help="kinetic energy per grain ending both relaxations (default: the "
                         "scene's)")
    ap.add_argument("--max-steps", type=int, default=None,
                    help="step cap of relax and of each step-strain phase (default: the "
                         "scene's 500000, enough to 48x48 except frictionless packings "
                         "just above the jump; 96x96 and 192x192 near the jump: 4000000)")
    args = ap.parse_args(argv)
    spec = dict(REDUCED if args.reduced else FULL)
    for key, val in (("nu", args.nu), ("mu", args.mu), ("n_side", args.n_side),
                     ("seeds", args.seeds)):
        if val:
            spec[key] = tuple(val)
    return main_common(args, points(spec, args.ke_threshold, args.max_steps))


if __name__ == "__main__":
    sys.exit(main())
