"""Per-run tables: static points (end of relax, step strain) and shear runs (steady
means, drift), and the CFBC runs grouped by applied normal stress."""
from __future__ import annotations

import numpy as np

from ..scene import stage_default
from .loading import _shear_rows


Z_VARIANTS = {
    "Z": "Z at the end of relax (SPEC §7)",
    "Z_step": "Z after the step strain's relaxation",
    "Z_nr": "Z_nr (rattlers removed), end of relax",
    "Z_rigid": "Z after the step strain where the packing carries a stress, else 0",
}


def stress_floor(scene, stage):
    """The confining stress below which a held packing carries no stress the static
    protocol resolves: the step strain's ``drift_floor`` x k_n (1e-6 k_n by default),
    the scale its end rule already treats as ~0 (protocols.StepStrain).

    Why it separates rigid from loose: a relaxation ended by the KE test at 1e-14 per
    grain leaves residual forces of order sqrt(2 k_n KE) ~ 1e-7 k_n per contact, and the
    loose packings' contacts of vanishing overlap carry N ~ 1e-13-1e-7 after it; a jammed
    packing carries N of order (dN/dnu)(nu - nu_c), and with the slope the ledger shows
    (N ~ 3.5e-4 at 0.0025 above the 96x96 jump, ~0.14 k_n per unit nu) the floor is
    reached within ~1e-5 of nu_c: it moves no jump reading by more than 1% of the 0.0025
    grid step."""
    kn = float(scene.get("contact", {}).get("kn", 1.0))
    floor = (stage or {}).get("drift_floor", stage_default("step_strain", "drift_floor"))
    return float(floor) * kn


def z_rigid(scene, stage, step):
    """Z_rigid of a step strain's result ``step`` (its attrs) under ``stage`` of
    ``scene``: the step's Z where the mean of both walls' N reaches ``stress_floor``,
    else 0; the step's Z as it is (nan included) where Z or N is not finite."""
    z = float(step.get("Z", np.nan))
    walls = [float(step[k]) for k in ("N", "N_bottom")
             if k in step and np.isfinite(float(step[k]))]
    if not (np.isfinite(z) and walls):
        return z
    return z if sum(walls) / len(walls) >= stress_floor(scene, stage) else 0.0


def static_table(runs):
    """Per static run: mu, count, size, seed, nu, Z, Z_nr, N, G, Z_step, N_step, Z_rigid,
    converged.

    Z, Z_nr and N are the relaxed state's (SPEC §7: read at the end of relax), N the mean
    of the top and bottom walls; G is the step strain's (nan when the run has none) and
    Z_step the coordination at the end of the step strain's own relaxation: in loose
    packings the relax stage can end with many contacts of vanishing overlap that the
    small kick of the step opens (see the report notes). Where the kick does not open
    them all (192x192 frictionless: Z 3.2 at N 4e-13 after the step) Z_step still counts
    contacts of a packing that holds no stress: Z_rigid is Z_step where N_step (the mean
    of both walls' N after the step) reaches ``stress_floor``, else 0 -- the coordination
    of a rigid network, which a jump is read from."""
    rows = []
    for r in runs:
        if "static" not in r.kinds:
            continue
        _, rel = r.result("relax")
        si, ss = r.result("step_strain", last=False)
        src = rel or ss
        if src is None:
            continue
        n_top, n_bot = src.get("N", np.nan), src.get("N_bottom", np.nan)
        z_step = float(ss.get("Z", np.nan)) if ss else np.nan
        n_step = (float(np.nanmean([ss.get("N", np.nan), ss.get("N_bottom", np.nan)]))
                  if ss else np.nan)
        rows.append({
            "path": r.path, "mu": r.mu, "count": r.count, "size": r.size_label,
            "seed": r.seed, "nu": float(src.get("nu", np.nan)),
            "Z": float(src.get("Z", np.nan)), "Z_nr": float(src.get("Z_nr", np.nan)),
            "N": float(np.nanmean([n_top, n_bot])),
            "G": float(ss.get("G", np.nan)) if ss else np.nan,
            # the bound the stress drifts put on G (SPEC §8), relative to |G|
            "G_err_rel": (abs(float(ss["G_err"]) / float(ss["G"]))
                          if ss and "G_err" in ss and ss.get("G") and
                          np.isfinite(ss["G_err"]) else np.nan),
            "Z_step": z_step, "N_step": n_step,
            "Z_rigid": z_rigid(r.scene, r.stage(si), ss) if ss else np.nan,
            "converged": bool(src.get("converged", True)) and
                         bool(ss.get("converged", True) if ss else True),
        })
    return rows


def _group_mean(nu, y, decimals=6):
    """Mean, std (over seeds) and count of y at each distinct nu."""
    nu = np.asarray(nu, float)
    y = np.asarray(y, float)
    key = np.round(nu, decimals)
    u = np.unique(key)
    m = np.array([np.nanmean(y[key == k]) if np.isfinite(y[key == k]).any() else np.nan
                  for k in u])
    s = np.array([np.nanstd(y[key == k]) if np.isfinite(y[key == k]).any() else np.nan
                  for k in u])
    c = np.array([np.isfinite(y[key == k]).sum() for k in u])
    return u, m, s, c


def shear_table(runs, kind):
    """One row per run of a shear kind: nu (CVBC: the box's), v, N applied, steady means."""
    rows = []
    for r in runs:
        if kind not in r.kinds:
            continue
        mask, _, _ = _shear_rows(r, kind)
        # the stage's results also without a series (a results-ledger point)
        idx, res = r.result(kind)
        st = r.stage(idx)
        row = {"path": r.path, "name": r.name, "mu": r.mu, "size": r.size_label,
               "count": r.count, "seed": r.seed, "velocity": float(res.get("velocity", st.get("velocity",
                                                                             np.nan))),
               "N_applied": float(st.get("normal_stress", np.nan)),
               "steps": int(res.get("steps", 0))}
        for k in ("nu", "Z", "Z_nr", "N", "sigma", "h", "kinetic_energy"):
            for suf in ("mean", "std", "sem"):
                row[f"{k}_{suf}"] = float(res.get(f"{k}_{suf}", np.nan))
        s = r.series
        if mask is not None and mask.any():
            nu = s["nu"][mask]
            row["strain_end"] = float(s["strain"][mask][-1])
            row["nu_start"], row["nu_min"], row["nu_max"] = (float(nu[0]), float(nu.min()),
                                                            float(nu.max()))
            # drift of nu across the steady window: last quarter minus third quarter
            q = nu.size // 4
            row["nu_drift"] = float(nu[3 * q:].mean() - nu[2 * q:3 * q].mean()) \
                if q >= 2 else float("nan")
            row["steady"] = bool(np.isfinite(row["nu_drift"]) and
                                 abs(row["nu_drift"]) <= max(3 * row["nu_sem"], 2e-3))
        else:
            # a results-ledger point: the drift its run directory gave when recorded
            stored = (getattr(r.run, "rec", None) or {}).get("measures") or {}
            for k in ("nu_drift", "steady"):
                if stored.get(k) is not None:
                    row[k] = stored[k]
        rows.append(row)
    return rows


def cfbc_points(rows):
    """CFBC runs of one (mu, v) grouped by applied N: the mean over runs of <nu> and <Z>,
    the mean within-run standard deviation (the paper's error bars: the fluctuation of
    the steady layer), the standard deviation of the run means, and whether at least
    half of the runs were steady in their averaging window."""
    by_n = {}
    for t in rows:
        by_n.setdefault(t["N_applied"], []).append(t)
    out = []
    for n_app in sorted(by_n):
        ts = by_n[n_app]
        # unknown (a results-ledger point, no series) counts as steady
        n_steady = sum(t.get("steady") is not False for t in ts)
        p = {"N": n_app, "runs": len(ts), "steady": 2 * n_steady >= len(ts)}
        for key in ("nu", "Z"):
            m = np.array([t[key + "_mean"] for t in ts])
            p[key + "_mean"] = float(m.mean())
            p[key + "_std"] = float(np.mean([t[key + "_std"] for t in ts]))
            p[key + "_spread"] = float(m.std(ddof=1)) if m.size > 1 else float("nan")
        out.append(p)
    return out
