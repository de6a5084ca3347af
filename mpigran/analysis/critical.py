"""The critical state up close (SPEC §8): for every shear run its inertial number I,
stiffness number κ, effective friction μ_eff = <σ>/<N>, the slope η of its stress
spectrum over a band fixed in units of the shear rate, and the gas and chain measures of
its contact snapshots, and the fit ν = ν_cs − a I^b (their figures: ``critical_figures``).

N in I, κ and the load threshold is the applied normal stress of a CFBC run and the
measured steady <N> of a CVBC run.
"""
from __future__ import annotations

import math

import numpy as np

from .chains import NO_LASTING_NOTE, run_means, snapshot_chains
from .loading import _shear_rows, _steady
from .plotting import _snapshot_frames, _wall_positions
from .rheology import (I_MAX, KAPPA_MIN, fit_inertial, inertial_number, steady_mass_area,
                       stiffness_number)
from .spectra import spectrum_slope
from .tables import shear_table

# eta is fitted over f / gamma_dot in this band (fluctuations with strain periods from
# 0.02 to 0.2): the same band in units of the shear rate for every run, so runs of
# different v and length compare; a run whose steady part or sampling does not resolve
# it has no eta
ETA_BAND = (5.0, 50.0)


def _mass_area(info):
    """(Σm, ΣπR²) of a run's grains: from its final radii and the scene's mass rule, or,
    for a results-ledger point (no arrays), Σm = count × mass (either mass rule has mean
    ``mass``) and ΣπR² = nu l h of its compaction result (l the scene's box length, or
    h itself: compaction ends at h = l)."""
    fin = info.run.final or {}
    if "radius" in fin:
        return steady_mass_area(info.scene, fin["radius"])
    mass = float(info.scene.get("grains", {}).get("mass", 1.0))
    _, comp = info.result("compact")
    length = info.scene.get("box", {}).get("length")
    if comp and "nu" in comp and "h" in comp and info.count:
        l = float(length) if length else float(comp["h"])
        return info.count * mass, float(comp["nu"]) * l * float(comp["h"])
    return float("nan"), float("nan")


def eta_over_shear_band(info, kind, gamma_dot, band=ETA_BAND):
    """(eta, eta_err) of the Welch spectrum of sigma over the steady part, fitted over
    f in band × gamma_dot; (None, reason) when the run does not resolve that band."""
    mask, _, _ = _shear_rows(info, kind)
    if mask is None:
        return None, "no series (a results-ledger point)"
    if not (gamma_dot > 0):
        return None, "no shear rate"
    s = info.series
    m = _steady(mask)
    t = s["time"][m]
    if t.size < 32:
        return None, "steady part under 32 samples"
    dt = float(np.median(np.diff(t)))
    keep = np.r_[True, np.abs(np.diff(t) - dt) < 1e-6 * dt]
    x = s["sigma"][m][keep]
    lo, hi = band[0] * gamma_dot, band[1] * gamma_dot
    if hi > 0.25 / dt:
        return None, "band above a half of the Nyquist frequency (sample more often)"
    # segments long enough that their lowest frequency is at or below the band's start
    nper = int(2 ** math.ceil(math.log2(max(1.0 / (lo * dt), 32))))
    if nper > x.size:
        return None, "steady part too short for the band's lowest frequency"
    try:
        sp = spectrum_slope(x, dt, band=(lo, hi), nperseg=nper)
    except ValueError as e:
        return None, str(e)
    return (sp.eta, sp.eta_err), None


def shear_measures(runs, kind, chains=True):
    """One row per run of a shear kind (``shear_cfbc`` or ``shear_cvbc``): the
    ``shear_table`` row plus ``N`` (the stress of I, κ and the load threshold), ``I``,
    ``kappa``, ``gamma_dot``, ``mu_eff``, ``eta``, ``eta_err``, ``eta_note`` and, for
    runs with contact snapshots in the shear stage, ``chains`` (``run_means``),
    ``chains_series`` (``chain_series``: the measures snapshot by snapshot against
    strain) and, from a run directory, ``_snaps`` [(step, series row, ChainSnapshot)]."""
    by_path = {r.path: r for r in runs}
    rows = []
    for t in shear_table(runs, kind):
        info = by_path[t["path"]]
        row = dict(t)
        n_load = t["N_applied"] if kind == "shear_cfbc" else t["N_mean"]
        row["N"] = n_load
        v, h = t["velocity"], t["h_mean"]
        if not np.isfinite(h):
            mask, _, _ = _shear_rows(info, kind)
            h = float(np.mean(info.series["h"][_steady(mask)])) if mask is not None \
                else float("nan")
        rate = info.stage(info.result(kind)[0]).get("shear_rate")
        if not np.isfinite(v) and rate:           # a stage given by its shear rate
            v = row["velocity"] = float(rate) * h
        row["gamma_dot"] = v / h if h > 0 else float("nan")
        # d = 2 R̄ of the scene (the unit x0 = 1 by default), as SPEC §1 defines it
        d = 2.0 * float(info.scene.get("grains", {}).get("radius_mean", 0.5))
        m_sum, a_sum = _mass_area(info)
        row["I"] = inertial_number(v, h, n_load, m_sum, a_sum, d=d)
        kn = float(info.scene.get("contact", {}).get("kn", 1.0))
        row["kappa"] = stiffness_number(kn, n_load)
        row["mu_eff"] = (t["sigma_mean"] / t["N_mean"] if t["N_mean"] > 0
                         else float("nan"))
        row["chains"], row["chains_series"], row["_snaps"] = {}, {}, []
        stored = (getattr(info.run, "rec", None) or {}).get("measures")
        if stored and not info.series:
            # a results-ledger point: what its run directory gave when it was recorded
            row.update({k: stored.get(k) for k in ("eta", "eta_err", "eta_note")})
            for k in ("nu_drift", "steady"):
                if stored.get(k) is not None:
                    row[k] = stored[k]
            row["chains"] = stored.get("chains") or {}
            row["chains_series"] = stored.get("chains_series") or {}
            rows.append(row)
            continue
        e, why = eta_over_shear_band(info, kind, row["gamma_dot"])
        row["eta"], row["eta_err"] = e if e else (None, None)
        row["eta_note"] = why
        if chains and info.scene.get("output", {}).get("contacts") and n_load > 0:
            row["_snaps"] = _run_snapshots(info, kind, n_load, d)
            row["chains"] = run_means([c for _, _, c in row["_snaps"]])
            row["chains_series"] = chain_series(
                [float(info.series["strain"][k]) for _, k, _ in row["_snaps"]],
                [c for _, _, c in row["_snaps"]])
        rows.append(row)
    return rows


def run_measures(run_dir, kind):
    """What a results-ledger point keeps of a shear run's analysis, which needs the run
    directory's series and snapshots (``shear_measures`` of that run alone): the
    spectral slope, the drift of nu, the gas and chain means and their values snapshot
    by snapshot."""
    from .loading import load_runs
    rows = shear_measures(load_runs([run_dir]), kind)
    if not rows:
        return None
    r = rows[0]
    out = {k: r.get(k) for k in ("eta", "eta_err", "eta_note", "nu_drift", "steady")}
    out["chains"] = r.get("chains") or {}
    out["chains_series"] = r.get("chains_series") or {}
    return out


def chain_series(strain, snaps):
    """The gas and chain measures snapshot by snapshot (lists against ``strain``): what
    a figure of their course in time needs, small enough for a results-ledger point."""
    if not snaps:
        return {}
    return {"strain": [float(x) for x in strain],
            "gas_fraction": [float(c.gas_fraction) for c in snaps],
            "chain_fraction": [float(c.chain_fraction) for c in snaps],
            "islands": [int(c.islands) for c in snaps],
            "island_size_mean": [float(c.island_mean) for c in snaps],
            "island_size_max": [int(c.island_max) for c in snaps],
            "spanning": [bool(c.spanning) for c in snaps]}


def _run_snapshots(info, kind, n_load, d):
    w = info.run.walls
    if not w:
        return []
    side = np.asarray(w["side"])
    out = []
    for step, k in _snapshot_frames(info):
        if step is None:
            continue
        snap = info.run.snapshot(step)
        if "contact_i" not in snap:
            continue
        wid, wx, wy, wr, length = _wall_positions(info, k, kind)
        out.append((step, k, snapshot_chains(snap, (wid, wx, wy, wr, side, length),
                                             n_load, d)))
    return out


def _num(x):
    if x is None:
        return None
    x = float(x)
    return x if math.isfinite(x) else None


def summary_rows(rows):
    """The rows as ``summary.json`` lists them (NaN as null)."""
    out = []
    for t in rows:
        c = t.get("chains") or {}
        out.append({
            "run": t["path"], "size": t["size"], "v": _num(t["velocity"]), "N": _num(t["N"]),
            "N_measured": _num(t["N_mean"]), "mu": _num(t["mu"]), "seed": int(t["seed"]),
            "I": _num(t["I"]), "kappa": _num(t["kappa"]), "nu_mean": _num(t["nu_mean"]),
            "nu_sem": _num(t["nu_sem"]), "Z_mean": _num(t["Z_mean"]),
            "mu_eff": _num(t["mu_eff"]), "eta": _num(t["eta"]),
            "eta_err": _num(t["eta_err"]),
            "steady": None if t.get("steady") is None else bool(t["steady"]),
            "gas_fraction": _num(c.get("gas_fraction")),
            "chain_fraction": _num(c.get("chain_fraction")),
            "islands_mean": _num(c.get("islands_mean")),
            "island_size_mean": _num(c.get("island_size_mean")),
            "island_size_max": _num(c.get("island_size_max")),
            "spanning_fraction": _num(c.get("spanning_fraction")),
            "snapshots": int(c.get("snapshots", 0)),
            "island_size_distribution": {str(k): int(m) for k, m in
                                         c.get("island_size_distribution", {}).items()},
            "lasting": c.get("lasting") if c else None,
        })
    return out


def inertial_fits(rows, kappa_min=KAPPA_MIN, I_max=I_MAX, n_boot=200):
    """Per mu: {"b1": InertialFit or None, "free": InertialFit or None, "error": ...} of
    the CFBC rows' <nu> against I on kappa >= kappa_min, I <= I_max."""
    out = {}
    for mu in sorted({round(t["mu"], 6) for t in rows}):
        sel = [t for t in rows if round(t["mu"], 6) == mu]
        args = (np.array([t["I"] for t in sel], float),
                np.array([t["nu_mean"] for t in sel], float))
        kw = dict(seeds=np.array([t["seed"] for t in sel]),
                  kappa=np.array([t["kappa"] for t in sel], float),
                  kappa_min=kappa_min, I_max=I_max, n_boot=n_boot)
        e = {}
        for key, b in (("b1", 1.0), ("free", None)):
            try:
                e[key] = fit_inertial(*args, b=b, **kw)
            except (ValueError, RuntimeError) as err:
                e[key] = None
                e[key + "_error"] = str(err)
        out[mu] = e
    return out


def same_inertial_number(rows, kappa_min=KAPPA_MIN, I_max=I_MAX, dex=0.1):
    """How closely CFBC points of different (v, N) but the same I agree in <nu> on the
    rigid branch (kappa >= kappa_min, I <= I_max): per mu, the (v, N) points (means over
    their seeds) grouped along I, a group holding the points within ``dex`` decades of
    its smallest I, and for each group of two or more points their I range, the spread
    of their seed means (max - min) and that of their single runs. The grid's
    applied stresses and speeds step by half a decade, so a group is one I."""
    out = []
    for mu in sorted({round(t["mu"], 6) for t in rows}):
        pts = {}
        for t in rows:
            if round(t["mu"], 6) == mu and t["kappa"] >= kappa_min and 0 < t["I"] <= I_max \
                    and np.isfinite(t["nu_mean"]):
                pts.setdefault((t["velocity"], t["N"]), []).append(t)
        pts = sorted(((float(np.mean([t["I"] for t in ts])),
                       float(np.mean([t["nu_mean"] for t in ts])), vn, ts)
                      for vn, ts in pts.items()), key=lambda p: p[0])
        k = 0
        while k < len(pts):
            grp = [p for p in pts[k:] if math.log10(p[0] / pts[k][0]) < dex]
            k += len(grp)
            if len(grp) < 2:
                continue
            means = [p[1] for p in grp]
            single = [t["nu_mean"] for p in grp for t in p[3]]
            out.append({"mu": mu, "I_min": grp[0][0], "I_max": grp[-1][0],
                        "points": [{"v": p[2][0], "N": p[2][1], "I": p[0], "nu_mean": p[1],
                                    "seeds": len(p[3])} for p in grp],
                        "spread": max(means) - min(means),
                        "spread_runs": max(single) - min(single)})
    return out


def fit_summary(fits, kappa_min=KAPPA_MIN, I_max=I_MAX):
    """``cfbc.inertial_fit`` of summary.json: the b = 1 fit of mu = 0.5 (or of the mu
    with a fit), with the b-free fit beside it, and every mu's in ``by_mu``."""
    def one(mu, e):
        f = e.get("b1")
        d = f.as_dict() if f else {"nu_cs": None, "nu_cs_err": None, "a": None, "b": 1.0,
                                   "kappa_min": kappa_min, "I_max": I_max,
                                   "error": e.get("b1_error")}
        d["mu"] = mu
        d["b_free"] = e["free"].as_dict() if e.get("free") else {
            "error": e.get("free_error")}
        return d
    by_mu = {f"{mu:g}": one(mu, e) for mu, e in fits.items()}
    pick = 0.5 if 0.5 in fits and fits[0.5].get("b1") else next(
        (mu for mu, e in fits.items() if e.get("b1")), 0.5 if 0.5 in fits else
        next(iter(fits), None))
    head = one(pick, fits[pick]) if pick in fits else {
        "nu_cs": None, "nu_cs_err": None, "a": None, "b": None, "kappa_min": kappa_min,
        "I_max": I_max, "error": "no CFBC runs"}
    head["by_mu"] = by_mu
    return head


def lasting_note(rows):
    """A note when some snapshots were classified by the force threshold alone."""
    bad = [t for t in rows if t.get("chains") and not t["chains"].get("lasting", True)]
    if not bad:
        return None
    return f"{len(bad)} run(s) without prev_contact_i/j in their snapshots: " + \
        NO_LASTING_NOTE
