"""Finite-size analysis (issue 17) on built sweeps whose answer is known: jumps at
nu_c(L) = nu_inf - c / L with a seed-to-seed spread shrinking as 1/L."""
import numpy as np

from mpigran.analysis.finite_size import extrapolate, finite_size, seed_jumps, side

NU_INF, C = 0.82, 0.3
STEP = 0.0025


def _rows(sizes=(12, 24, 48, 96, 192), seeds=(1, 2, 3), mu=0.5):
    rows = []
    grid = np.round(np.arange(0.76, 0.86 + 1e-9, STEP), 6)
    for L in sizes:
        for s in seeds:
            jump = NU_INF - C / L + (s - 2) * 0.3 / L       # spread 0.6 / L over seeds
            for nu in grid:
                z = 0.0 if nu < jump else 3.4 + 5.0 * (nu - jump) ** 0.5
                rows.append({"mu": mu, "count": L * L, "size": f"{L}x{L}", "seed": s,
                             "nu": float(nu), "Z": z, "N": 0.0, "G": 0.0})
    return rows


def test_seed_jumps_bracket_each_seed():
    rows = [r for r in _rows(sizes=(24,)) if r["seed"] == 1]
    (lo, hi), = seed_jumps(rows).values()
    jump = NU_INF - C / 24 - 0.3 / 24
    assert lo < jump <= hi and abs(hi - lo - STEP) < 1e-9


def test_nu_c_of_size_width_and_extrapolation():
    rows = _rows()
    assert {side(r) for r in rows} == {12, 24, 48, 96, 192}
    res = finite_size(rows, {})[0.5]
    sizes = res["sizes"]
    for L, e in sizes.items():
        true = NU_INF - C / L
        # the pooled jump lies within the bracket's resolution of the seeds' spread
        assert abs(e["seed_jump_mean"] - true) <= STEP, (L, e["seed_jump_mean"], true)
        assert e["jump"]["bracket"][0] < e["jump"]["bracket"][1]
    widths = [sizes[L]["width"] for L in sorted(sizes)]
    # the seeds' spread is 0.6 / L, read to one grid step
    for L, w in zip(sorted(sizes), widths):
        assert abs(w - 0.6 / L) <= STEP + 1e-9, (L, w)
    assert widths[0] > widths[-1]
    ext = res["extrapolation"]["seeds"]
    assert abs(ext["nu_inf"] - NU_INF) <= 2 * STEP, ext
    assert abs(ext["lambda"] - 1.0) < 0.5, ext


def test_extrapolation_with_few_sizes_bounds_lambda():
    L = np.array([24, 48, 96])
    y = NU_INF - C / L
    ext = extrapolate(L, y)
    assert ext["lambda_range"] == [0.5, 2.0]
    # lambda = 1 is the middle fit: exact; the others widen the error bar
    assert abs(ext["nu_inf"] - NU_INF) < 1e-9 and ext["nu_inf_err"] > 0
