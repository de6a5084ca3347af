"""The paper's CFBC shear (Figure 4): 24x24 grains relaxed at nu = 0.84, then sheared under
an applied normal stress N; the layer finds its own steady solid fraction. mu = 0.5 at
v = 1e-4 and 1e-3 for N = 1e-6 .. 1e-2, and frictionless grains at v = 1e-4, N = 1e-4.
Then the report (<nu> and <Z> against N).

    nice -n 19 python jobs/paper/sweep_cfbc.py --reduced --out runs/cfbc_reduced
    nice -n 19 python jobs/paper/sweep_cfbc.py --out runs/cfbc      # strain 1 each: hours
    # a subset, longer: the self-organised plateau at v = 1e-4
    python jobs/paper/sweep_cfbc.py --mu 0.5 --velocity 1e-4 --normal-stress 1e-6 1e-5 \
        1e-4 1e-3 --strain 3 --seeds 1 2 --out runs/cfbc_long

    # the critical state up close (issue 16): the (v, N) grid, into the results ledger
    nice -n 19 python jobs/paper/sweep_cfbc.py --grid --study cfbc_grid --out runs/cfbc_grid
    # larger layers at the 24x24 layer's shear rate (issue 17): v = 1e-3's, N = 1e-5, 1e-3
    nice -n 19 python jobs/paper/sweep_cfbc.py --grid --n-side 48 --mu 0.5 --velocity 1e-3 \
        --normal-stress 1e-5 1e-3 --seeds 1 --study cfbc_large --out runs/cfbc_large

Resumable: finished points (a /results/<i>_shear_cfbc group, or a ledger file of the same
scene under today's protocol) are skipped, interrupted ones continue from their
checkpoint.
"""
import os
import sys

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from sweeplib import Point, common_args, fmt, main_common, run_points  # noqa: E402,F401

SCENE = "cfbc_24x24.toml"
RATE_SCENE = "cfbc_rate.toml"      # the same layer driven at a shear rate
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


# The critical state up close (issue 16, SPEC §8): every (v, N) of a grid, mu = 0.5,
# three seeds where the plateau and the I-fit are read (v <= 1e-3) and two elsewhere,
# and mu = 0 on a subset; strain 2 each (the steady state is read over the second half),
# SNAPSHOTS contact snapshots spread over the stage for the gas and chain measures.
GRID_V = (1e-4, 3e-4, 1e-3, 3e-3, 1e-2)
GRID_N = (1e-7, 1e-6, 1e-5, 1e-4, 1e-3, 1e-2)
GRID_MU0 = [(1e-4, n) for n in (1e-6, 1e-4, 1e-2)] + [(1e-3, n) for n in (1e-6, 1e-4, 1e-2)]
GRID_STRAIN = 2.0
SNAPSHOTS = 40
DT = 0.0475          # the default dt of the paper's grains (t_col/50), to space snapshots


def grid_points(seeds=(1, 2, 3), strain=GRID_STRAIN, n_side=24):
    """(v, N) grid points, highest velocity first within a seed (cheapest first). A box
    of another size (``n_side``) is sheared at the 24x24 layer's shear rate v / H, so
    that the inertial number matches (SPEC §8): its points are named by that v, with
    the size in front (``cfbc_n48_...``)."""
    out = []
    big = n_side != 24
    tag = f"n{n_side}_" if big else ""
    for seed in seeds:
        spec = [(0.5, v, n) for v in GRID_V for n in GRID_N
                if seed <= 2 or v <= 1e-3]
        if seed <= 2:
            spec += [(0.0, v, n) for v, n in GRID_MU0]
        for mu, v, n in sorted(spec, key=lambda t: (-t[1], t[2], t[0])):
            steps = strain * H / (v * DT)
            every = max(1000, int(round(steps / SNAPSHOTS, -2)))
            drive = (f"stages.2.shear_rate={v / H:.6g}" if big
                     else f"stages.2.velocity={v}")
            out.append(Point(
                name=f"cfbc_{tag}mu{fmt(mu)}_v{fmt(v)}_N{fmt(n)}_e{fmt(strain)}_s{seed}",
                scene=RATE_SCENE if big else SCENE,
                overrides=[f"contact.mu={mu}", f"grains.seed={seed}",
                           *([f"grains.n_side={n_side}"] if big else []),
                           drive, f"stages.2.normal_stress={n}",
                           f"stages.2.strain={strain}",
                           f"stages.2.ramp_time={RAMP_FRACTION * strain * H / v:.6g}",
                           f"output.snapshot_every={every}",
                           f"output.checkpoint_every={max(every, 200000)}"],
                done="shear_cfbc"))
    return out


def main(argv=None):
    ap = common_args(__doc__.splitlines()[0], "runs/sweep_cfbc")
    ap.add_argument("--strain", type=float, help="shear strain per run (override)")
    ap.add_argument("--seeds", type=int, nargs="+", default=[1])
    ap.add_argument("--mu", type=float, nargs="+", help="only these friction coefficients")
    ap.add_argument("--velocity", type=float, nargs="+", help="only these wall velocities")
    ap.add_argument("--normal-stress", type=float, nargs="+", help="only these N")
    ap.add_argument("--grid", action="store_true",
                    help="the (v, N) grid of the critical state study (issue 16): "
                         f"v = {', '.join(fmt(v) for v in GRID_V)}, N = 1e-7..1e-2, "
                         f"strain {fmt(GRID_STRAIN)}, {SNAPSHOTS} contact snapshots each")
    ap.add_argument("--n-side", type=int, default=24,
                    help="with --grid: grains per side; other sizes than 24 are sheared at "
                         "the 24x24 layer's shear rate (v / 24) so that I matches")
    args = ap.parse_args(argv)
    if args.grid:
        pts = grid_points(tuple(args.seeds) if args.seeds != [1] else (1, 2, 3),
                          args.strain or GRID_STRAIN, args.n_side)
        for k, col in (("mu", 0), ("velocity", 1), ("normal_stress", 2)):
            keep = getattr(args, k)
            if keep:
                key = {"mu": "contact.mu=", "velocity": "stages.2.velocity=",
                       "normal_stress": "stages.2.normal_stress="}[k]
                scale = 1.0
                if k == "velocity" and args.n_side != 24:
                    key, scale = "stages.2.shear_rate=", 1.0 / H
                pts = [p for p in pts if any(
                    abs(float(next(o for o in p.overrides if o.startswith(key))
                              .split("=")[1]) - x * scale) <= 1e-5 * max(abs(x * scale),
                                                                          1e-300)
                    for x in keep)]
        return main_common(args, pts)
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
