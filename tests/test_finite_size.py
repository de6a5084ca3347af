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


def test_seeds_sharing_a_bracket_do_not_pin_the_extrapolation():
    """When all seeds fall in one bracket (as at 96 and 192 in the ledger), the sem of
    their midpoints is rounding noise (~1e-12). Each size's
    error must still carry the grid's resolution, step / sqrt(12): then nu_c(inf) comes
    with an uncertainty of that order and lies within it of the truth, instead of a fit
    forced through the midpoints of the largest sizes."""
    rows = []
    grid = np.round(np.arange(0.76, 0.86 + 1e-9, STEP), 6)
    for L in (12, 24, 48, 96, 192):
        for seed in (1, 2, 3):
            jump = NU_INF - C / L + seed * 1e-6          # the seeds agree to the grid
            rows += [{"mu": 0.5, "count": L * L, "size": f"{L}x{L}", "seed": seed,
                      "nu": float(nu), "Z": 0.0 if nu < jump else 3.4, "N": 0.0,
                      "G": 0.0} for nu in grid]
    res = finite_size(rows, {})[0.5]
    big = res["sizes"][192]
    assert big["width"] < 1e-9 and big["seed_jump_sem"] < 1e-9      # one shared bracket
    assert abs(big["resolution"] - STEP / np.sqrt(12.0)) < 1e-9
    ext = res["extrapolation"]["seeds"]
    assert ext["nu_inf_err"] > 0.2 * STEP / np.sqrt(12.0), ext
    assert abs(ext["nu_inf"] - NU_INF) <= 3 * max(ext["nu_inf_err"], STEP / np.sqrt(12.0))


def test_extrapolation_with_few_sizes_bounds_lambda():
    L = np.array([24, 48, 96])
    y = NU_INF - C / L
    ext = extrapolate(L, y)
    assert ext["lambda_range"] == [0.5, 2.0]
    # lambda = 1 is the middle fit: exact; the others widen the error bar
    assert abs(ext["nu_inf"] - NU_INF) < 1e-9 and ext["nu_inf_err"] > 0


def test_bulk_jump_removes_a_wall_share_falling_as_one_over_L():
    """Built sweeps whose interior is always 4 B / L denser than the nominal nu (the wall
    bands, 4 of the L rows, B looser): the interior's jump then sits at nu_c(L) + 4 B / L,
    and with nu_c(L) = nu_inf - 4 B / L it is nu_inf at every size."""
    from mpigran.analysis.finite_size import bulk_jumps
    B = 0.075
    rows = []
    bands = {}
    grid = np.round(np.arange(0.76, 0.86 + 1e-9, STEP), 6)
    for L in (24, 48, 96):
        for s in (1, 2, 3):
            jump = NU_INF - 4 * B / L
            for nu in grid:
                path = f"L{L}s{s}nu{nu}"
                rows.append({"path": path, "mu": 0.5, "count": L * L, "size": f"{L}x{L}",
                             "seed": s, "nu": float(nu), "Z": 0.0 if nu < jump else 3.4,
                             "N": 0.0, "G": 0.0})
                bands[path] = {"bottom": nu - B, "top": nu - B, "interior": nu + 4 * B / L}
    res = finite_size(rows, {}, bands)[0.5]
    for L, e in res["sizes"].items():
        # the interior nu of the two points around the jump, by construction
        assert abs(e["bulk_jump_mean"] - NU_INF) <= 0.5 * STEP + 1e-12, (L, e)
        assert abs(e["seed_jump_mean"] - (NU_INF - 4 * B / L)) <= 0.5 * STEP + 1e-12
    # the size dependence between L = 24 and 96 that each extrapolation carries: the
    # grid's resolution for the interior, the wall share 4 B (1/24 - 1/96) for nominal nu
    span = 1 / 24 - 1 / 96
    ext = res["extrapolation"]
    assert abs(ext["bulk"]["c"]) * span <= STEP
    assert ext["seeds"]["c"] * span > 3 * STEP
    assert abs(ext["bulk"]["nu_inf"] - NU_INF) <= STEP
    assert abs(ext["seeds"]["nu_inf"] - NU_INF) <= STEP
    m, sem, per = bulk_jumps(rows[:0], bands)
    assert np.isnan(m) and per == {}


def test_cfbc_by_size_pairs_layers_at_one_shear_rate():
    """Runs of two sizes at one (mu, N, shear rate) are put side by side with the static
    nu_c of their size; a size alone, or another shear rate, is left out."""
    from mpigran.analysis.finite_size import cfbc_by_size
    fs = {0.5: {"sizes": {24: {"seed_jump_mean": 0.81, "bulk_jump_mean": 0.819},
                          48: {"seed_jump_mean": 0.812, "bulk_jump_mean": 0.818}}}}
    t = [{"mu": 0.5, "N_applied": 1e-5, "gamma_dot": 4.2e-5, "count": 576, "I": 0.013,
          "nu_mean": 0.808 + 0.001 * k} for k in range(3)]
    t += [{"mu": 0.5, "N_applied": 1e-5, "gamma_dot": 4.1e-5, "count": 2304, "I": 0.012,
           "nu_mean": 0.811}]
    t += [{"mu": 0.5, "N_applied": 1e-5, "gamma_dot": 4.2e-4, "count": 576, "I": 0.13,
           "nu_mean": 0.79}]
    out = cfbc_by_size(t, fs)
    assert [(r["L"], r["runs"]) for r in out] == [(24, 3), (48, 1)]
    assert abs(out[0]["nu_mean"] - 0.809) < 1e-12 and abs(out[0]["nu_sem"] - 0.001 /
                                                           np.sqrt(3)) < 1e-12
    assert out[1]["static_nu_c"] == 0.812 and out[1]["static_bulk_nu_c"] == 0.818


def _ledger_point(tmp_path, nu, z_step, n_step, kn=1.0, floor=None):
    """A static ledger point (scene text and results only) written under tmp_path."""
    from mpigran import ledger
    extra = "" if floor is None else f"drift_floor = {floor}\n"
    text = (f'name = "p{nu}"\n[grains]\nn_side = 96\nseed = 1\n[contact]\nkn = {kn}\n'
            f'mu = 0.0\n[box]\nsolid_fraction = {nu}\n[[stages]]\ntype = "compact"\n'
            f'[[stages]]\ntype = "relax"\n[[stages]]\ntype = "step_strain"\n{extra}')
    res = {"1_relax": {"Z": 3.7, "N": 2e-7, "N_bottom": 2e-7, "nu": nu},
           "2_step_strain": {"Z": z_step, "N": n_step, "N_bottom": n_step, "nu": nu,
                             "G": 0.0}}
    rec = {"format": ledger.FORMAT, "name": f"p{nu}", "scene": text, "results": res}
    ledger.write_point(tmp_path / f"p{nu}.json", rec)


def test_a_held_packing_without_stress_is_not_rigid(tmp_path):
    """Z >= 1 after the step at a confining stress of ~0 (contacts of vanishing overlap
    the step did not open: 192x192 frictionless, Z 3.2 at N 4e-13) reads as loose; the
    floor is the step strain's drift_floor x k_n, and the jump moves to the first point
    that carries a stress."""
    from mpigran.analysis.loading import load_runs
    from mpigran.analysis.tables import static_table
    _ledger_point(tmp_path, 0.8475, 0.04, 1e-17)
    _ledger_point(tmp_path, 0.85, 3.2, 4e-13)
    _ledger_point(tmp_path, 0.8525, 3.7, 4e-4)
    rows = {r["nu"]: r for r in static_table(load_runs([tmp_path]))}
    assert rows[0.85]["Z_step"] == 3.2 and rows[0.85]["Z_rigid"] == 0.0
    assert rows[0.8525]["Z_rigid"] == 3.7 and rows[0.8475]["Z_rigid"] == 0.0
    assert seed_jumps(list(rows.values())) == {1: (0.85, 0.8525)}
    # without Z_rigid (Z_step alone) the point of vanishing stress would read as jammed
    bare = [{k: v for k, v in r.items() if k != "Z_rigid"} for r in rows.values()]
    assert seed_jumps(bare) == {1: (0.8475, 0.85)}


def test_the_stress_floor_scales_with_the_stiffness(tmp_path):
    """The floor is a stress: drift_floor x k_n. With k_n = 1e4 a packing at N = 1e-3
    (an overlap of 1e-7) holds no stress the protocol resolves; at k_n = 1 it does."""
    from mpigran.analysis.loading import load_runs
    from mpigran.analysis.tables import static_table
    _ledger_point(tmp_path, 0.85, 3.5, 1e-3, kn=1e4)
    _ledger_point(tmp_path, 0.86, 3.5, 1e-3, kn=1.0)
    _ledger_point(tmp_path, 0.87, 3.5, 1e-3, kn=1.0, floor=1e-2)
    rows = {r["nu"]: r for r in static_table(load_runs([tmp_path]))}
    assert rows[0.85]["Z_rigid"] == 0.0 and rows[0.86]["Z_rigid"] == 3.5
    assert rows[0.87]["Z_rigid"] == 0.0


def test_time_to_solution_reads_the_jump_as_the_report_does(tmp_path):
    """scaling/time_to_solution.py picks the points near the jump by the same Z_rigid as
    ``mpigran report``: a point of contacts at vanishing stress counts as loose there
    too, and the floor follows k_n and the stage's drift_floor."""
    import importlib.util
    import json
    import sys
    from pathlib import Path
    from mpigran.analysis.loading import load_runs
    from mpigran.analysis.tables import static_table
    _ledger_point(tmp_path, 0.85, 3.5, 1e-3, kn=1e4)
    _ledger_point(tmp_path, 0.86, 3.5, 1e-3, kn=1.0)
    _ledger_point(tmp_path, 0.87, 3.5, 1e-3, kn=1.0, floor=1e-2)
    _ledger_point(tmp_path, 0.88, 3.2, 4e-13)
    scaling = Path(__file__).resolve().parents[1] / "scaling"
    sys.path.insert(0, str(scaling))
    try:
        spec = importlib.util.spec_from_file_location("tts", scaling / "time_to_solution.py")
        tts = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(tts)
    finally:
        sys.path.remove(str(scaling))
    rows = {r["nu"]: r["Z_rigid"] for r in static_table(load_runs([tmp_path]))}
    points = [json.loads(p.read_text()) for p in tmp_path.glob("*.json")]
    read = {d["results"]["2_step_strain"]["nu"]: tts.z_step(d) for d in points}
    assert read == rows == {0.85: 0.0, 0.86: 3.5, 0.87: 0.0, 0.88: 0.0}
