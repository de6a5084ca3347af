"""mpigran.analysis: the fits recover known nu_c and alpha, spectrum slopes of known
processes, and a tiny static sweep goes through ``report`` end to end."""
import importlib.util
import math
import os
import sys

import numpy as np
import pytest

from mpigran import analysis
from mpigran.analysis import (bootstrap, fit_jump, fit_power_law, fit_proportional,
                              spectrum_slope)

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
NU = np.round(np.arange(0.75, 0.9601, 0.01), 3)


def synthetic(nu_c, alpha, A, Z_c=0.0, seeds=3, noise=0.05, seed=0):
    rng = np.random.default_rng(seed)
    nu = np.repeat(NU, seeds)
    above = nu >= nu_c
    Z = np.where(above, Z_c + A * np.clip(nu - nu_c, 0, None) ** alpha, 0.0)
    return nu, Z + above * rng.normal(0.0, noise, nu.size)


@pytest.mark.parametrize("nu_c, alpha, A", [(0.83, 0.5, 6.0), (0.805, 0.3, 5.0),
                                            (0.8125, 0.8, 12.0)])
def test_power_law_recovers_nu_c_and_alpha(nu_c, alpha, A):
    nu, Z = synthetic(nu_c, alpha, A)
    f = fit_power_law(nu, Z)
    # noise 0.05 on Z ~ 1..3 with 3 seeds x 22 points: a few 1e-3 in nu_c, ~0.05 in alpha
    assert abs(f.nu_c - nu_c) < 0.004
    assert abs(f.alpha - alpha) < 0.1
    assert abs(f.A - A) < 0.25 * A
    assert 0 < f.nu_c_err < 0.01 and 0 < f.alpha_err < 0.1
    # the covariance errors are honest: the truth lies within ~4 of them
    assert abs(f.nu_c - nu_c) < 4 * f.nu_c_err + 1e-4
    np.testing.assert_allclose(f(np.array([nu_c - 0.01])), 0.0)


def test_power_law_without_noise_is_exact():
    nu = NU
    Z = 6.0 * np.clip(nu - 0.83, 0, None) ** 0.5
    f = fit_power_law(nu, Z)
    assert abs(f.nu_c - 0.83) < 2e-4 and abs(f.alpha - 0.5) < 5e-3


def test_jump_form_recovers_the_jump():
    nu_c, Z_c, A, alpha = 0.8125, 3.4, 10.0, 0.7
    nu, Z = synthetic(nu_c, alpha, A, Z_c=Z_c)
    f = fit_jump(nu, Z)
    # the data only bracket nu_c: it must fall between the two sampled nu around it
    assert f.bracket == (0.81, 0.82)
    assert 0.81 < f.nu_c <= 0.82 and math.isclose(f.nu_c_err, 0.005, rel_tol=1e-9)
    assert abs(f.Z_c - Z_c) < 0.4
    assert abs(f.alpha - alpha) < 0.25
    assert f(np.array([0.80]))[0] == 0.0 and f(np.array([0.9]))[0] > Z_c
    # the paper's form fitted to the same data puts nu_c at the jump with a small alpha
    p = fit_power_law(nu, Z)
    assert 0.805 < p.nu_c < 0.82 and p.alpha < alpha


def test_bootstrap_over_seeds():
    nu, Z = synthetic(0.83, 0.5, 6.0, seeds=4)
    b = bootstrap(fit_power_law, nu, Z, n_boot=40, polish=False)
    assert b["_mode"] == "seeds within nu" and b["_n"] >= 30
    assert 0 < b["nu_c"] < 0.01 and 0 < b["alpha"] < 0.1
    one = bootstrap(fit_power_law, NU, 6.0 * np.clip(NU - 0.83, 0, None) ** 0.5,
                    n_boot=20, polish=False)
    assert one["_mode"] == "points"


def test_fit_proportional():
    x = np.linspace(0, 1, 20)
    c, err, r2 = fit_proportional(x, 2.5 * x)
    assert math.isclose(c, 2.5) and err < 1e-12 and math.isclose(r2, 1.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_spectrum_slope_white_noise_and_random_walk(seed):
    x = np.random.default_rng(seed).normal(size=8192)
    white = spectrum_slope(x, dt=4.75)
    walk = spectrum_slope(np.cumsum(x), dt=4.75)
    # Welch over ~64 segments: the binned log-spectrum scatters by ~0.05 in slope
    assert abs(white.eta) < 0.2
    assert abs(walk.eta + 2.0) < 0.2
    assert walk.band[0] < walk.band[1] <= 0.5 / 4.75
    assert white.f.shape == white.psd.shape


def test_spectrum_needs_samples():
    with pytest.raises(ValueError):
        spectrum_slope(np.zeros(10), 1.0)


def _sweep_module(name="sweep_static"):
    path = os.path.join(ROOT, "jobs", "paper", name + ".py")
    spec = importlib.util.spec_from_file_location(name, path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


def test_reduced_static_sweep_through_report(tmp_path):
    """12x12 frictionless packings at four solid fractions, one seed, each run serial in
    this process, then the report: figures exist and nu_c lies in a physical band."""
    sweep = _sweep_module()
    spec = {"nu": (0.78, 0.82, 0.86, 0.90), "mu": (0.0,), "n_side": (12,), "seeds": (1,)}
    pts = sweep.points(spec)
    root = tmp_path / "sweep"
    ran, skipped, failed = sweep.run_points(pts, str(root), in_process=True,
                                            log=lambda m: None)
    assert not failed and len(ran) == 4
    # resumable: a second call finds every point finished
    ran2, skipped2, _ = sweep.run_points(pts, str(root), in_process=True, log=lambda m: None)
    assert ran2 == [] and len(skipped2) == 4

    out = tmp_path / "report"
    res = analysis.report([str(root)], str(out), n_boot=20)
    assert (out / "fig2_static.png").stat().st_size > 10_000
    assert (out / "summary.md").is_file()
    fits = res["fits"]
    pw = fits[(0.0, "12x12")]["power"]
    assert 0.78 < pw.nu_c < 0.9, pw
    rows = analysis.static_table(res["runs"])
    dense = max(rows, key=lambda r: r["nu"])
    assert dense["Z"] > 3.0 and dense["G"] > 0 and dense["N"] > 0
    text = (out / "summary.md").read_text()
    assert "0.83 ± 0.01" in text            # the paper's value beside ours
    assert "Fig. 1 skipped" in text and "Fig. 4 skipped" in text


def test_shear_sweeps_through_report(tmp_path):
    """The CVBC and CFBC drivers' points on a 10x10 box, sheared fast and briefly (each run
    serial, in this process), then the report: Fig. 1, 3, 4 and the CFBC force chains are
    drawn, and the chains' panels are the runs at N = 1e-6 and 1e-3, with the paper's
    trend: <Z> rises with the applied stress (fewer, weaker chains at 1e-6)."""
    cv, cf = _sweep_module("sweep_cvbc"), _sweep_module("sweep_cfbc")
    small = ["grains.n_side=10", "output.contacts=true", "output.snapshot_every=400",
             "output.checkpoint_every=0"]
    pts = cv.points({"nu": (0.84,), "velocity": (1e-2,), "extra": (), "seeds": (1,),
                     "strain": 0.3, "snapshot_every": 400})
    pts += cf.points([(0.5, 1e-2, 1e-6, 0.3), (0.5, 1e-2, 1e-3, 0.3)], seed=1)
    for p in pts:
        p.overrides += small
    # the N = 1e-6 layer keeps no snapshots: its chains panel is drawn from /final
    pts[1].overrides.append("output.snapshot_every=0")
    root = tmp_path / "sweep"
    ran, _, failed = cv.run_points(pts, str(root), in_process=True, log=lambda m: None)
    assert not failed and len(ran) == 3
    out = tmp_path / "report"
    res = analysis.report([str(root)], str(out), n_boot=10)
    for name in ("fig1_force_chains.png", "fig3_cvbc.png", "fig4_cfbc.png",
                 "fig4_cfbc_chains.png"):
        assert (out / name).stat().st_size > 10_000, name
    text = (out / "summary.md").read_text()
    assert "![fig4 chains](fig4_cfbc_chains.png)" in text
    chains = [ln for ln in text.splitlines() if ln.startswith("- N = ")]
    assert len(chains) == 2 and "N = 1e-06" in chains[0] and "N = 0.001" in chains[1]
    cfbc = {t["N_applied"]: t for t in analysis.shear_table(res["runs"], "shear_cfbc")}
    assert set(cfbc) == {1e-6, 1e-3}
    assert cfbc[1e-3]["Z_mean"] > cfbc[1e-6]["Z_mean"]
    assert cfbc[1e-3]["nu_mean"] > cfbc[1e-6]["nu_mean"]   # the fast, light layer dilates

    # SPEC §8 in summary.json: a row per CFBC run with I and kappa from their definitions
    import json
    summ = json.loads((out / "summary.json").read_text())
    rows = {r["N"]: r for r in summ["cfbc"]["runs"]}
    assert set(rows) == {1e-6, 1e-3}
    need = {"v", "N", "mu", "seed", "I", "kappa", "nu_mean", "nu_sem", "Z_mean", "mu_eff",
            "eta", "gas_fraction", "islands_mean", "spanning_fraction"}
    assert all(need <= set(r) for r in rows.values())
    by_n = {r.stage(r.result("shear_cfbc")[0])["normal_stress"]: r for r in res["runs"]
            if "shear_cfbc" in r.kinds}
    for n_app, r in rows.items():
        info = by_n[n_app]
        rad = np.asarray(info.run.final["radius"])
        t = cfbc[n_app]
        # unit masses (the scene's default): rho_g = count / sum(pi R^2)
        rho = rad.size / (math.pi * (rad ** 2).sum())
        # d = 2 R̄ = 1, the scene's mean diameter (the unit of length)
        I = t["velocity"] / t["h_mean"] * 1.0 * math.sqrt(rho / n_app)
        assert r["I"] == pytest.approx(I, rel=1e-9)
        assert r["kappa"] == pytest.approx(1.0 / n_app)
        if t["N_mean"] > 0:
            assert r["mu_eff"] == pytest.approx(t["sigma_mean"] / t["N_mean"])
        else:                    # a layer blown apart carries no stress: no mu_eff
            assert r["mu_eff"] is None
    # the N = 1e-6 layer kept no snapshots: no gas measures; the other has them
    assert rows[1e-6]["gas_fraction"] is None and rows[1e-6]["snapshots"] == 0
    g = rows[1e-3]
    assert g["snapshots"] > 0 and 0 <= g["gas_fraction"] <= 1
    assert 0 <= g["spanning_fraction"] <= 1 and g["islands_mean"] >= 0
    assert summ["cfbc"]["inertial_fit"]["kappa_min"] == 1e3
    assert summ["cfbc"]["inertial_fit"]["I_max"] == 0.1
    assert len(summ["cvbc"]["runs"]) == 1 and summ["cvbc"]["runs"][0]["gas_fraction"] is not None
    for name in ("fig5_inertial.png", "fig6_gas_chains.png", "fig7_gas_islands.png"):
        assert (out / name).stat().st_size > 10_000, name

    # the same CFBC runs, and the CVBC run, as results-ledger points (no arrays): I and
    # kappa the same, from the compaction's nu l h instead of the radii; eta, the drift
    # and the gas measures (means and snapshot by snapshot) as their run directories
    # gave them when recorded; the report from the ledger alone draws no series (Fig. 3
    # skipped, with a note) but the gas measures over strain
    from mpigran import ledger
    led = tmp_path / "ledger"
    led.mkdir()
    cv_info = next(r for r in res["runs"] if "shear_cvbc" in r.kinds)
    for info in list(by_n.values()) + [cv_info]:
        ledger.write_point(str(led / (os.path.basename(info.path) + ".json")),
                           ledger.record(info.path, "shear_test"))
    res2 = analysis.report([str(led)], str(tmp_path / "report_ledger"), n_boot=10)
    assert any(n.startswith("Fig. 3 skipped") for n in res2["notes"])
    cv1, cv2 = res["cvbc_measures"][0], res2["cvbc_measures"][0]
    assert cv1["chains_series"]["strain"] and \
        cv2["chains_series"] == json.loads(json.dumps(cv1["chains_series"]))
    assert len(cv1["chains_series"]["gas_fraction"]) == cv1["chains"]["snapshots"]
    assert np.mean(cv1["chains_series"]["spanning"]) == \
        pytest.approx(cv1["chains"]["spanning_fraction"])
    assert (tmp_path / "report_ledger" / "fig6_gas_chains.png").stat().st_size > 10_000
    rows2 = {r["N"]: r for r in json.loads(
        (tmp_path / "report_ledger" / "summary.json").read_text())["cfbc"]["runs"]}
    assert set(rows2) == set(rows) and res2["cfbc_measures"]
    for n_app, r in rows2.items():
        assert r["I"] == pytest.approx(rows[n_app]["I"], rel=1e-9)
        assert r["kappa"] == rows[n_app]["kappa"]
        for k in ("eta", "eta_err", "steady", "gas_fraction", "islands_mean",
                  "spanning_fraction", "snapshots", "island_size_distribution"):
            assert r[k] == rows[n_app][k], k


def test_fit_inertial_recovers_nu_cs_and_bootstraps_seeds():
    """nu = 0.812 - 0.25 I on the rigid branch, each seed offset by -1e-3, 0 or +1e-3
    (balanced, so the fit over all seeds is exact), plus runs outside the cuts far off the
    line: the fit must leave those out, and the bootstrap over seeds sees the offsets."""
    I = np.array([1e-4, 3e-4, 1e-3, 3e-3, 1e-2, 3e-2])
    off = {1: -1e-3, 2: 0.0, 3: 1e-3}
    Is = np.concatenate([I for _ in off] + [np.array([1e-3, 0.3])])
    seeds = np.concatenate([np.full(I.size, s) for s in off] + [np.array([1, 2])])
    nu = 0.812 - 0.25 * Is + np.array([off.get(s, 0.0) for s in seeds])
    kappa = np.full(Is.size, 1e5)
    kappa[-2] = 100.0                      # soft: outside kappa >= 1e3
    nu[-2:] = 0.70                         # and the inertial one: outside I <= 0.1
    f = analysis.fit_inertial(Is, nu, seeds=seeds, kappa=kappa)
    assert f.n == 3 * I.size and f.seeds == 3
    assert f.nu_cs == pytest.approx(0.812, abs=1e-9) and f.a == pytest.approx(0.25, rel=1e-6)
    assert f.errors.startswith("bootstrap over 3 seeds")
    # resampling three seeds of offsets ±1e-3: the spread of their mean, ~5e-4
    assert 1e-4 < f.nu_cs_err < 1.5e-3
    one = analysis.fit_inertial(Is[seeds == 2], nu[seeds == 2])
    assert one.errors == "fit covariance" and one.nu_cs == pytest.approx(0.812, abs=1e-9)
    free = analysis.fit_inertial(I, 0.812 - 0.5 * I ** 0.6, b=None)
    assert free.b == pytest.approx(0.6, abs=1e-3) and free.nu_cs == pytest.approx(0.812,
                                                                                   abs=1e-5)
    with pytest.raises(ValueError):
        analysis.fit_inertial(Is, nu, kappa=np.full(Is.size, 10.0))


def test_eta_by_point_groups_seeds():
    """Slopes of the seeds of one (nu, v) are averaged with the standard error of the
    mean; a point with one seed has no error."""
    from types import SimpleNamespace as NS
    table = [{"path": f"s{k}", "nu_mean": 0.84 + 1e-5 * k, "velocity": 1e-3} for k in range(4)]
    table.append({"path": "g", "nu_mean": 0.78, "velocity": 1e-3})
    etas = [-2.0, -2.2, -1.8, -2.4]
    spectra = {f"s{k}": NS(eta=e) for k, e in enumerate(etas)}
    spectra["g"] = NS(eta=-0.1)
    g = analysis.eta_by_point(table, spectra)
    assert [x["n"] for x in g] == [1, 4]
    assert g[1]["eta_mean"] == pytest.approx(np.mean(etas))
    assert g[1]["eta_sem"] == pytest.approx(np.std(etas, ddof=1) / 2)
    assert np.isnan(g[0]["eta_sem"]) and g[0]["eta_mean"] == -0.1


def test_cfbc_points_average_runs_per_stress():
    """Runs at one applied N are averaged; the error bar is the mean within-run std (the
    paper's fluctuation bars) and the spread is the std of the run means."""
    rows = [{"N_applied": 1e-4, "nu_mean": m, "nu_std": 0.002, "Z_mean": 2.0 + k,
             "Z_std": 0.1, "steady": k != 0} for k, m in enumerate((0.810, 0.812, 0.814))]
    rows.append({"N_applied": 1e-6, "nu_mean": 0.80, "nu_std": 0.003, "Z_mean": 1.5,
                 "Z_std": 0.2, "steady": False})
    p = analysis.cfbc_points(rows)
    assert [x["N"] for x in p] == [1e-6, 1e-4] and [x["runs"] for x in p] == [1, 3]
    assert p[1]["nu_mean"] == pytest.approx(0.812)
    assert p[1]["nu_std"] == pytest.approx(0.002)
    assert p[1]["nu_spread"] == pytest.approx(0.002)
    assert p[1]["Z_mean"] == pytest.approx(3.0)
    assert p[1]["steady"] and not p[0]["steady"] and np.isnan(p[0]["nu_spread"])


def test_sweep_point_lock(tmp_path):
    """Two drivers on one sweep directory: a point whose driver.lock names a live process
    of this host is skipped, not run a second time; a lock left by a process that is
    gone is taken over and the point runs; the lock is released after the run."""
    import socket
    sweep = _sweep_module()
    finished = sys.modules["sweeplib"].finished
    pts = sweep.points({"nu": (0.80,), "mu": (0.0,), "n_side": (6,), "seeds": (1,)})
    root = tmp_path / "sweep"
    out = pts[0].out(str(root))
    os.makedirs(out)
    lock = os.path.join(out, "driver.lock")
    host = socket.gethostname()
    with open(lock, "w") as f:
        f.write(f"{host} {os.getppid()}")          # alive: the process that ran pytest
    ran, _, failed = sweep.run_points(pts, str(root), in_process=True, log=lambda m: None)
    assert not failed and not finished(out, pts[0].done)
    assert os.path.isfile(lock)
    with open(lock, "w") as f:
        f.write(f"{host} 999999999")                 # above any pid_max: no such process
    ran, _, failed = sweep.run_points(pts, str(root), in_process=True, log=lambda m: None)
    assert not failed and ran == [pts[0].name] and finished(out, pts[0].done)
    assert not os.path.exists(lock)


def _fake_shear_run(sigma, dt, velocity, h):
    """A run object as ``critical`` reads it: one CFBC shear stage (index 2) whose series
    is ``sigma`` sampled every ``dt``, with the stage's velocity and a constant h."""
    from types import SimpleNamespace as NS
    n = sigma.size
    series = {"time": dt * np.arange(n), "stage": np.full(n, 2), "sigma": sigma,
              "h": np.full(n, h), "strain": velocity * dt * np.arange(n) / h}
    res = {"velocity": velocity}
    return NS(series=series, result=lambda kind, last=True: (2, res))


def test_eta_over_a_band_fixed_in_shear_rate():
    """The band is f/gamma_dot in [5, 50]: a random walk gives eta ≈ -2 and white noise
    ≈ 0 there; a run whose steady half is shorter than one period of the band's lowest
    frequency has no eta, and says why."""
    from mpigran.analysis.critical import ETA_BAND, eta_over_shear_band
    rng = np.random.default_rng(3)
    dt, h = 1.0, 24.0
    # gamma_dot such that the band is [5e-4, 5e-3] in 1/t0: well inside the Nyquist range
    gd = 1e-4
    x = rng.normal(size=2 ** 17)
    walk, _ = eta_over_shear_band(_fake_shear_run(np.cumsum(x), dt, gd * h, h), "shear_cfbc",
                                  gd)
    white, _ = eta_over_shear_band(_fake_shear_run(x, dt, gd * h, h), "shear_cfbc", gd)
    assert abs(walk[0] + 2.0) < 0.3 and abs(white[0]) < 0.3
    # the steady half holds 2^10 samples, fewer than 1 / (5 gamma_dot dt) = 2000
    short, why = eta_over_shear_band(_fake_shear_run(x[:2 ** 11], dt, gd * h, h),
                                     "shear_cfbc", gd)
    assert short is None and "too short" in why
    # sampled too coarsely for the band's top (50 gamma_dot above a quarter of Nyquist)
    coarse, why = eta_over_shear_band(_fake_shear_run(x, 10.0, 1e-3 * h, h), "shear_cfbc",
                                      1e-3)
    assert coarse is None and "Nyquist" in why
    assert ETA_BAND == (5.0, 50.0)


def test_fit_inertial_counts_distinct_inertial_numbers():
    """Seeds of one (v, N) differ in I by ~1% (their h and radii): two such runs are one
    point, not a line, and b free needs four distinct I."""
    with pytest.raises(ValueError, match="distinct I"):
        analysis.fit_inertial(np.array([1e-3, 1.01e-3]), np.array([0.81, 0.70]),
                              seeds=np.array([1, 2]))
    I = np.repeat([1e-4, 1e-3, 1e-2], 2) * np.tile([1.0, 1.01], 3)
    nu = 0.81 - 0.3 * I
    assert analysis.fit_inertial(I, nu).nu_cs == pytest.approx(0.81, abs=1e-9)
    with pytest.raises(ValueError, match="distinct I"):
        analysis.fit_inertial(I, nu, b=None)


def test_same_inertial_number_groups_points_of_one_I():
    """Points of different (v, N) with I within 0.1 decade are one group; its spread is
    that of the seed means, the single runs' beside it; soft (kappa < 1e3) and inertial
    (I > 0.1) runs and lone I values make no group."""
    from mpigran.analysis.critical import same_inertial_number

    def run(v, N, I, nu, seed, kappa=1e5):
        return {"mu": 0.5, "velocity": v, "N": N, "I": I, "kappa": kappa,
                "nu_mean": nu, "seed": seed}
    rows = [run(1e-4, 1e-6, 4.1e-3, 0.808, 1), run(1e-4, 1e-6, 4.1e-3, 0.810, 2),
            run(1e-3, 1e-4, 4.3e-3, 0.812, 1), run(1e-3, 1e-4, 4.3e-3, 0.816, 2),
            run(1e-2, 1e-2, 4.2e-3, 0.830, 1, kappa=100.0),     # soft: left out
            run(1e-3, 1e-7, 0.12, 0.72, 1), run(1e-2, 1e-5, 0.12, 0.74, 1),  # I > 0.1
            run(1e-4, 1e-2, 4e-5, 0.828, 1)]                    # alone at its I
    g = same_inertial_number(rows)
    assert len(g) == 1
    assert [(p["v"], p["N"]) for p in g[0]["points"]] == [(1e-4, 1e-6), (1e-3, 1e-4)]
    assert g[0]["spread"] == pytest.approx(0.814 - 0.809)
    assert g[0]["spread_runs"] == pytest.approx(0.816 - 0.808)
    # 0.12 decade apart: two groups of one, so none
    rows[2]["I"] = rows[3]["I"] = 4.1e-3 * 10 ** 0.12
    assert same_inertial_number(rows) == []
