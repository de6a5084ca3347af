"""``mpigran report``: every figure and table of the given run directories, and the
markdown summary."""
from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from .critical import (ETA_BAND, fit_summary, inertial_fits, lasting_note,
                       same_inertial_number, shear_measures, summary_rows)
from .critical_figures import fig_gas_measures, fig_inertial, fig_islands
from .finite_size import (cfbc_by_size, cfbc_by_size_md, fig_finite_size, finite_size,
                          finite_size_md, run_bands, wall_bands)
from .loading import PAPER, load_runs
from .rheology import I_MAX, KAPPA_MIN
from .shear import fig_cfbc, fig_cfbc_chains, fig_cvbc, fig_force_chains
from .spectra import cvbc_spectra, eta_by_point
from .static import static_fits, fig_static
from .tables import _group_mean, shear_table, static_table


def _f(x, nd=3):
    if x is None or (isinstance(x, float) and not np.isfinite(x)):
        return "–"
    if isinstance(x, float) and x != 0 and (abs(x) < 1e-3 or abs(x) >= 1e4):
        return f"{x:.{max(nd - 1, 1)}e}"
    return f"{x:.{nd}f}"


def _pm(v, e, nd=3):
    return f"{_f(v, nd)} ± {_f(e, nd)}" if e is not None and np.isfinite(e) else _f(v, nd)


_LABELS = {}


def _set_labels(paths):
    """Short names of run directories for tables: the basename, or parent/basename where
    basenames repeat (the same point in two sweeps)."""
    _LABELS.clear()
    base = [os.path.basename(p) for p in paths]
    for p, b in zip(paths, base):
        _LABELS[p] = b if base.count(b) == 1 else os.path.join(
            os.path.basename(os.path.dirname(p)), b)


def _label(path):
    return _LABELS.get(path, os.path.basename(path))


def _md_table(header, rows):
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(c) for c in r) + " |" for r in rows]
    return "\n".join(lines)


def report(dirs, out_dir, n_boot=100):
    """Figures (PNG) and ``summary.md`` of the run directories ``dirs`` into ``out_dir``.

    ``dirs``: run directories, or directories holding run directories (searched
    recursively for run.h5). Returns {"figures": [paths], "summary": path, "fits": ...}.
    """
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    notes = []
    runs = load_runs(dirs, warn=notes.append)
    _set_labels([r.path for r in runs])
    md = ["# mpigran report", "",
          f"{len(runs)} run(s) from: " + ", ".join(f"`{d}`" for d in dirs), ""]
    kinds = {k: sum(k in r.kinds for r in runs)
             for k in ("static", "shear_cvbc", "shear_cfbc")}
    md.append("Static sweep points: {static}; CVBC runs: {shear_cvbc}; CFBC runs: "
              "{shear_cfbc}.".format(**kinds))
    md.append("")
    figures = []

    # ---- Fig 1
    p, meta = fig_force_chains(runs, out, notes)
    if p:
        figures.append(p)
        md += ["## Fig. 1 — force chains (CVBC)", "",
               f"![fig1]({os.path.basename(p)})", "",
               f"Run `{meta['run']}`, {meta['n_snapshots']} snapshots in the shear stage's "
               "steady part (its second half, or the whole stage if it has fewer than "
               "two there): most "
               f"jammed at step {meta['jammed'][0]} (Z = {meta['jammed'][1]:.2f}, "
               f"{meta['jammed'][2]} loaded contacts), loosest at step {meta['loose'][0]} "
               f"(Z = {meta['loose'][1]:.2f}, {meta['loose'][2]} loaded contacts). Wall "
               "grains at a snapshot are rebuilt from the final /walls and the stage "
               "velocity.", ""]

    # ---- Fig 2
    rows = static_table(runs)
    fits = static_fits(rows, n_boot=n_boot) if rows else {}
    p = fig_static(rows, fits, out, notes)
    if p:
        figures.append(p)
        md += ["## Fig. 2 — static packings", "", f"![fig2]({os.path.basename(p)})", ""]
        md += _static_md(rows, fits)
    bands = run_bands(runs) if rows else {}
    fsize = finite_size(rows, fits, bands) if rows else {}
    if any(len(e["sizes"]) >= 2 for e in fsize.values()):
        p = fig_finite_size(fsize, out)
        if p:
            figures.append(p)
            md += [f"![fig8]({os.path.basename(p)})", ""]
        md += finite_size_md(fsize, wall_bands(runs, bands))

    # ---- Fig 3
    cv = shear_table(runs, "shear_cvbc")
    spectra = cvbc_spectra(runs) if cv else {}
    p = fig_cvbc(runs, cv, spectra, out, notes)
    if p:
        figures.append(p)
        md += ["## Fig. 3 — CVBC shear", "", f"![fig3]({os.path.basename(p)})", "",
               "Means over the second half of the shear stage (± std of the series; sem "
               "by block averaging). eta: log-log slope of the Welch spectrum of sigma "
               "over that same half, fitted in the band given (paper: ~0 below nu_c, "
               "~-2 above).", ""]
        md.append(_md_table(
            ["run", "mu", "nu", "v", "strain", "<Z> ± std", "<sigma> ± sem", "<N> ± sem",
             "eta ± err", "band (1/t0)"],
            [[_label(t["path"]), _f(t["mu"], 2), _f(t["nu_mean"], 4),
              f"{t['velocity']:g}", _f(t.get("strain_end", np.nan), 3),
              _pm(t["Z_mean"], t["Z_std"], 2), _pm(t["sigma_mean"], t["sigma_sem"]),
              _pm(t["N_mean"], t["N_sem"]),
              _pm(spectra[t["path"]].eta, spectra[t["path"]].eta_err, 2)
              if t["path"] in spectra else "–",
              (f"{spectra[t['path']].band[0]:.2g}–{spectra[t['path']].band[1]:.2g}"
               if t["path"] in spectra else "–")]
             for t in sorted(cv, key=lambda t: (t["nu_mean"], t["velocity"]))]))
        md.append("")
        groups = eta_by_point(cv, spectra)
        if any(g["n"] > 1 for g in groups):
            md += ["Spectral slopes over seeds (mean ± standard error of the seeds' eta; "
                   "paper: ~0 below nu_c, ~-2 above):", ""]
            md.append(_md_table(["nu", "v", "seeds", "eta mean ± sem", "eta range"],
                                [[_f(g["nu"], 4), f"{g['velocity']:g}", str(g["n"]),
                                  _pm(g["eta_mean"], g["eta_sem"], 2),
                                  f"{g['eta_min']:.2f} … {g['eta_max']:.2f}"]
                                 for g in groups]))
            md.append("")

    # ---- Fig 4
    cf = shear_table(runs, "shear_cfbc")
    p = fig_cfbc(cf, fits, out, notes)
    if p:
        figures.append(p)
        md += ["## Fig. 4 — CFBC shear", "", f"![fig4]({os.path.basename(p)})", "",
               "Steady state = second half of the shear stage. <N> is the measured normal "
               "stress on the top wall (it should average to the applied N).", ""]
        md.append(_md_table(
            ["run", "mu", "v", "N applied", "<N> measured", "strain", "nu range in stage",
             "<nu> ± std", "sem(nu)", "nu drift", "<Z> ± std", "<Z_nr>", "paper <nu>",
             "paper <Z>"],
            [[_label(t["path"]), _f(t["mu"], 2), f"{t['velocity']:g}",
              f"{t['N_applied']:g}", _f(t["N_mean"]), _f(t.get("strain_end", np.nan), 3),
              f"{_f(t.get('nu_min', np.nan), 3)}–{_f(t.get('nu_max', np.nan), 3)}",
              _pm(t["nu_mean"], t["nu_std"], 4), _f(t["nu_sem"], 4),
              _f(t.get("nu_drift", np.nan), 4) + (" (!)" if t.get("steady") is False else ""),
              _pm(t["Z_mean"], t["Z_std"], 2), _f(t["Z_nr_mean"], 2)] + _paper_cfbc(t)
             for t in sorted(cf, key=lambda t: (t["mu"], t["velocity"], t["N_applied"]))]))
        md += ["", "nu drift: mean nu over the last quarter of the stage minus that over "
               "the third quarter; (!) marks a drift above max(3 sem, 0.002), i.e. a layer "
               "that has not reached its steady state within the stage."]
        # (a results-ledger point has no series: its drift as recorded, no nu range)
        bad = [t for t in cf if t.get("steady") is False]
        if bad:
            notes.append(f"{len(bad)} CFBC run(s) not steady in the averaging window: " +
                         ", ".join(f"`{_label(t['path'])}` (" + (
                             f"nu {t['nu_start']:.3f} at the first shear row, "
                             f"{t['nu_min']:.3f}–{t['nu_max']:.3f} over the stage)"
                             if "nu_start" in t else f"nu drift {t['nu_drift']:+.4f})")
                                   for t in bad[:8]))
        md += ["", "Paper: <nu> ≈ 0.805 for N in 1e-6..1e-3 at v = 1e-4 (mu = 0.5), "
               "above nu_c at N = 1e-2, below it at v = 1e-3 with N <= 1e-5; "
               "frictionless <nu> ≈ 0.835.", ""]
        p, meta = fig_cfbc_chains(runs, out, notes)
        if p:
            figures.append(p)
            md += [f"![fig4 chains]({os.path.basename(p)})", ""] + \
                  [f"- N = {m['N']:g} (`{_label(m['run'])}`): <nu> = {m['nu_mean']:.4f}, "
                   f"<Z> = {m['Z_mean']:.2f}; drawn at step {m['step']} (Z = {m['Z']:.2f}, "
                   f"{m['contacts']} loaded contacts)" for m in meta] + [""]

    # ---- SPEC §8: I, kappa, the critical state, gas and chains
    cfm = shear_measures(runs, "shear_cfbc") if cf else []
    cvm = shear_measures(runs, "shear_cvbc") if cv else []
    ifits = inertial_fits(cfm, n_boot=n_boot) if cfm else {}
    if cfm or cvm:
        md += _critical_md(runs, cfm, cvm, ifits, fits, out, figures, notes)
    by_size = cfbc_by_size(cfm, fsize) if cfm else []
    if by_size:
        md += cfbc_by_size_md(by_size)
    summary = {"cfbc": {"runs": summary_rows(cfm), "inertial_fit": fit_summary(ifits),
                        "same_I": same_inertial_number(cfm),
                        "by_size": by_size,
                        "eta_band_over_shear_rate": list(ETA_BAND)},
               "cvbc": {"runs": summary_rows(cvm)},
               "static": {"finite_size": {f"{mu:g}": {"sizes": {str(L): v for L, v in
                                                               e["sizes"].items()},
                                                     "extrapolation": e["extrapolation"]}
                                          for mu, e in fsize.items()}}}
    json_path = out / "summary.json"
    json_path.write_text(json.dumps(_json_clean(summary), indent=1, allow_nan=False))

    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path = out / "summary.md"
    path.write_text("\n".join(md))
    return {"figures": figures, "summary": str(path), "fits": fits, "notes": notes,
            "summary_json": str(json_path), "cfbc_measures": cfm, "cvbc_measures": cvm,
            "inertial_fits": ifits,
            "runs": runs}


def _paper_cfbc(t):
    for mu, v, N, nu, nus, Z, zs in PAPER["cfbc"]:
        if abs(t["mu"] - mu) < 1e-9 and abs(t["velocity"] - v) < 1e-12 and \
                abs(t["N_applied"] - N) < 1e-12 * max(N, 1):
            return [f"{nu} ± {nus}", f"{Z} ± {zs}"]
    return ["–", "–"]


def _fit_cells(e):
    """Table cells of one Z variant's fits: power nu_c, alpha; jump nu_c, Z_c, alpha."""
    pw, jp = e.get("power"), e.get("jump")
    pb = pw.boot if pw is not None and pw.boot else {}
    jb = jp.boot if jp is not None and jp.boot else {}
    return [
        f"{_pm(pw.nu_c, pw.nu_c_err, 4)} / {_f(pb.get('nu_c'), 4)}" if pw else "–",
        f"{_pm(pw.alpha, pw.alpha_err, 2)} / {_f(pb.get('alpha'), 2)}" if pw else "–",
        (f"{_f(jp.nu_c, 4)} in ({_f(jp.bracket[0], 3)}, {_f(jp.bracket[1], 3)}]"
         f" / {_f(jb.get('nu_c'), 4)}") if jp else "–",
        _pm(jp.Z_c, jp.Z_c_err, 2) if jp else "–",
        _pm(jp.alpha, jp.alpha_err, 2) if jp else "–",
    ]


def _static_md(rows, fits):
    md = []
    md.append("Z, Z_nr, N at the end of relaxation (SPEC §7), G and Z after the step "
              "strain; mean ± std over seeds.")
    md.append("")
    tab = []
    for mu, size in sorted({(r["mu"], r["size"]) for r in rows}):
        sel = [r for r in rows if r["mu"] == mu and r["size"] == size]
        nu = np.array([r["nu"] for r in sel])
        col = {k: _group_mean(nu, [r.get(k, np.nan) for r in sel]) for k in
               ("Z", "Z_nr", "Z_step", "N", "G", "converged")}
        gerr = {}
        for r in sel:
            key = round(r["nu"], 6)
            g = r.get("G_err_rel", np.nan)
            if np.isfinite(g):
                gerr[key] = max(gerr.get(key, 0.0), g)
        u, _, _, c = col["Z"]
        for k in range(u.size):
            m = {key: (v[1][k], v[2][k]) for key, v in col.items()}
            tab.append([_f(mu, 2), size, _f(u[k], 3), int(c[k]), _pm(*m["Z"], 2),
                        _f(m["Z_nr"][0], 2), _pm(*m["Z_step"], 2), _pm(*m["N"]),
                        _pm(*m["G"]),
                        _f(gerr[round(u[k], 6)], 4) if round(u[k], 6) in gerr else "–",
                        f"{int(round(m['converged'][0] * c[k]))}/{int(c[k])}"])
    md.append(_md_table(["mu", "size", "nu", "seeds", "Z", "Z_nr", "Z after step", "N",
                         "G", "max G_err/G", "converged"], tab))
    md += ["", "G_err: the bound the wall stress's last drifts put on G (SPEC §8); a step "
           "strain with G_err above 1% of |G| is not converged."]
    md.append("")
    md.append("### Fits")
    md.append("")
    md.append("Power law (paper): Z = A (nu - nu_c)^alpha above nu_c, 0 below, fitted to "
              "every point (grid search, then curve_fit); errors: fit covariance / "
              "bootstrap std. Jump form (SPEC §7): Z = Z_c + A (nu - nu_c)^alpha above "
              "nu_c, 0 below; the data only bracket its nu_c between two sampled nu "
              "(covariance error = half the bracket). The bootstrap resamples seeds within "
              "each nu (or points, with one seed). Paper: nu_c(0) = 0.83 ± 0.01, alpha_0 "
              "= 0.5 ± 0.1; nu_c(0.5) = 0.805 ± 0.01, alpha_0.5 = 0.3 ± 0.05.")
    md.append("")
    ft = []
    order = sorted(fits.items(), key=lambda kv: (kv[0][0], str(kv[0][1])))
    for (mu, size), e in order:
        ref = PAPER["static"].get(round(mu, 6), {})
        ft.append([_f(mu, 2), size, f"{e['n']} ({e['n_nu']} nu, {e['seeds']} seeds)"] +
                  _fit_cells(e)[:2] +
                  [_pm(ref["nu_c"][0], ref["nu_c"][1], 3) if ref else "–",
                   _pm(ref["alpha"][0], ref["alpha"][1], 2) if ref else "–"] +
                  _fit_cells(e)[2:] +
                  [(f"{_f(e['N_prop'][0], 3)} (R² {_f(e['N_prop'][2], 2)})"
                    if "N_prop" in e else "–"),
                   f"{_f(e['G_prop'][0], 4)} (R² {_f(e['G_prop'][2], 2)})"])
    md.append(_md_table(
        ["mu", "size", "points", "nu_c (cov / boot)", "alpha (cov / boot)", "paper nu_c",
         "paper alpha", "jump nu_c (bracket) / boot", "jump Z_c", "jump alpha",
         "N = c Z (nu-nu_c): c", "G = b Z: b"], ft))
    md.append("")
    md.append("The same fits of the other coordination measures (Z after the step strain's "
              "relaxation; Z_nr without rattlers):")
    md.append("")
    at = []
    for (mu, size), e in order:
        for k, ek in e.get("alt", {}).items():
            at.append([_f(mu, 2), size, k] + _fit_cells(ek))
    md.append(_md_table(["mu", "size", "measure", "nu_c (cov / boot)", "alpha (cov / boot)",
                         "jump nu_c (bracket) / boot", "jump Z_c", "jump alpha"], at))
    md.append("")
    nc = [r for r in rows if not r["converged"]]
    if nc:
        md.append(f"{len(nc)} static run(s) did not reach the relaxation threshold "
                  "(`converged = false`): " + ", ".join(f"`{_label(r['path'])}`"
                                                        for r in nc[:10]))
        md.append("")
    loose = [r for r in rows if np.isfinite(r["Z_step"]) and r["Z"] > 0.5 and
             r["Z_step"] < 0.1 * r["Z"]]
    if loose:
        md.append(f"{len(loose)} static run(s) end relax with Z > 0.5 but lose almost all "
                  "their contacts in the step strain (contacts of vanishing overlap in an "
                  "unjammed packing, Z_nr = 0, N ≈ 0): " +
                  ", ".join(f"`{_label(r['path'])}` (Z {r['Z']:.2f} -> "
                            f"{r['Z_step']:.2f}, N {r['N']:.1e})" for r in loose[:8]))
        md.append("")
    limp = [r for r in rows if np.isfinite(r.get("Z_rigid", np.nan)) and
            r["Z_step"] >= 1.0 and r["Z_rigid"] == 0.0]
    if limp:
        md.append(f"{len(limp)} static run(s) keep Z >= 1 after the step strain at a "
                  "confining stress below the step strain's drift_floor x k_n (contacts of "
                  "vanishing overlap the step did not open; counted as loose, Z_rigid = "
                  "0): " + ", ".join(f"`{_label(r['path'])}` (Z {r['Z_step']:.2f}, "
                                     f"N {r['N_step']:.1e})" for r in limp[:8]))
        md.append("")
    neg = [r for r in rows if np.isfinite(r["G"]) and r["G"] < 0 and r["Z_nr"] > 0]
    if neg:
        md.append(f"{len(neg)} rigid packing(s) (Z_nr > 0) with G < 0, i.e. the step's "
                  "stress change is below the relaxation's residual stress (relax deeper, "
                  "`ke_threshold`): " + ", ".join(f"`{_label(r['path'])}` "
                                                  f"(G {r['G']:.3g})" for r in neg[:8]))
        md.append("")
    return md


def _critical_md(runs, cfm, cvm, ifits, static, out, figures, notes):
    """The section on SPEC §8: per-run I, kappa, mu_eff, eta and gas/chain means, the fit
    of nu = nu_cs - a I^b, and its figures."""
    md = ["## The critical state up close (SPEC §8)", "",
          "I = (v/h) d sqrt(rho_g/N) with rho_g = sum m / sum pi R^2 and d twice the mean "
          "radius; kappa = k_n/N; N is the applied stress (CFBC) or the measured steady "
          "<N> (CVBC). mu_eff = <sigma>/<N>. eta: slope of the Welch spectrum of sigma "
          f"over f/gamma_dot in [{ETA_BAND[0]:g}, {ETA_BAND[1]:g}] (the same band in units "
          "of the shear rate for every run; – where the run does not resolve it). Gas "
          "and chains over the steady part's contact snapshots: a contact bears load when "
          "fn > 0.1 N d and it existed 2 t_col earlier; gas grains have no load-bearing "
          "contact, chain grains two or more (wall contacts count); islands are gas "
          "grains joined by Laguerre neighbours (periodic in x); spanning: load-bearing "
          "contacts join the walls.", ""]
    header = ["run", "mu", "v", "N", "I", "kappa", "<nu> ± sem", "<Z>", "mu_eff",
              "eta ± err", "snaps", "gas", "chain", "islands", "mean island",
              "largest", "spanning"]

    def cells(t):
        c = t.get("chains") or {}
        return [_label(t["path"]), _f(t["mu"], 2), f"{t['velocity']:g}", _f(t["N"]),
                _f(t["I"]), f"{t['kappa']:.2g}" if np.isfinite(t["kappa"]) else "–",
                _pm(t["nu_mean"], t["nu_sem"], 4), _f(t["Z_mean"], 2), _f(t["mu_eff"], 3),
                _pm(t["eta"], t["eta_err"], 2) if t["eta"] is not None else "–",
                str(c.get("snapshots", 0)), _f(c.get("gas_fraction"), 2),
                _f(c.get("chain_fraction"), 2), _f(c.get("islands_mean"), 1),
                _f(c.get("island_size_mean"), 1), _f(c.get("island_size_max"), 1),
                _f(c.get("spanning_fraction"), 2)]
    for name, rows in (("CFBC", cfm), ("CVBC", cvm)):
        if rows:
            md += [f"{name} runs:", ""]
            key = ((lambda t: (t["mu"], t["velocity"], t["N"], t["seed"])) if name == "CFBC"
                   else (lambda t: (t["mu"], round(t["nu_mean"], 4), t["velocity"],
                                    t["seed"])))
            md.append(_md_table(header, [cells(t) for t in sorted(rows, key=key)]))
            md.append("")
            why = {}
            for t in rows:
                if t["eta"] is None and t["eta_note"]:
                    why.setdefault(t["eta_note"], []).append(t)
            for reason, ts in why.items():
                notes.append(f"{name}: no eta over f/gamma_dot in [{ETA_BAND[0]:g}, "
                             f"{ETA_BAND[1]:g}] for {len(ts)} run(s): {reason}")
    if cfm:
        md += [f"Fit of nu = nu_cs - a I^b to the CFBC runs with kappa >= {KAPPA_MIN:g} and "
               f"I <= {I_MAX:g} (the rigid, dense-flow branch); b = 1 as da Cruz et al. "
               "(PRE 72, 021309, 2005) and, as a check, b free. Errors: bootstrap over "
               "seeds (whole seeds resampled) with >= 2 seeds, otherwise the fit's "
               "covariance.", ""]
        tab = []
        for mu, e in ifits.items():
            for key, lab in (("b1", "b = 1"), ("free", "b free")):
                f = e.get(key)
                if f is None:
                    tab.append([_f(mu, 2), lab, "–", "–", "–", "–", e.get(key + "_error", "")])
                    continue
                tab.append([_f(mu, 2), lab, _pm(f.nu_cs, f.nu_cs_err, 4),
                            _pm(f.a, f.a_err, 3), _pm(f.b, f.b_err, 2) if not f.b_fixed
                            else "1 (fixed)", f"{f.n} ({f.seeds} seeds)", f.errors])
        md.append(_md_table(["mu", "form", "nu_cs", "a", "b", "runs", "errors"], tab))
        md.append("")
        same = same_inertial_number(cfm)
        if same:
            md += [f"Runs of different (v, N) at the same I (kappa >= {KAPPA_MIN:g}, I <= "
                   f"{I_MAX:g}; points within 0.1 decade of I grouped): the spread of "
                   "their <nu> (seed means), and of the single runs in the group.", ""]
            md.append(_md_table(
                ["mu", "I", "(v, N) points", "<nu> of the points", "spread", "spread of "
                 "single runs"],
                [[_f(g["mu"], 2), f"{g['I_min']:.2g}–{g['I_max']:.2g}",
                  ", ".join(f"({p['v']:g}, {p['N']:g})" for p in g["points"]),
                  ", ".join(f"{p['nu_mean']:.4f}" for p in g["points"]),
                  f"{g['spread']:.4f}", f"{g['spread_runs']:.4f}"] for g in same]))
            md.append("")
        ref = [f"the paper's nu_c(mu={mu:g}) = {v}" for mu, v in PAPER["cfbc_nu_c"].items()
               if mu in ifits]
        st = [f"the static fit's nu_c(mu={mu:g}, {size}) = {e['power'].nu_c:.3f}"
              for (mu, size), e in sorted(static.items(), key=lambda kv: str(kv[0]))
              if "power" in e and round(mu, 6) in ifits]
        if ref or st:
            md += ["Beside nu_cs: " + "; ".join(ref + st) + ".", ""]
        p = fig_inertial(cfm, ifits, static, out, notes)
        if p:
            figures.append(p)
            md += [f"![nu(I)]({os.path.basename(p)})", ""]
    p = fig_gas_measures(cfm, cvm, out, notes)
    if p:
        figures.append(p)
        md += [f"![gas and chains]({os.path.basename(p)})", ""]
    p, meta = fig_islands(cfm, runs, out, notes) if cfm else (None, [])
    if p:
        figures.append(p)
        md += [f"![gas islands]({os.path.basename(p)})", ""] + \
              [f"- islands at N = {m['N']:g} (`{_label(m['run'])}`, step {m['step']}): gas "
               "fraction "
               f"{m['gas_fraction']:.2f}, {m['islands']} islands, "
               f"{'spanning' if m['spanning'] else 'not spanning'}" for m in meta] + [""]
    n = lasting_note(cfm + cvm)
    if n:
        notes.append(n)
    return md


def _json_clean(x):
    """NaN and infinities as null, numpy scalars as Python numbers (strict JSON)."""
    if isinstance(x, dict):
        return {str(k): _json_clean(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_json_clean(v) for v in x]
    if isinstance(x, (bool, np.bool_)):
        return bool(x)
    if isinstance(x, (int, np.integer)):
        return int(x)
    if isinstance(x, (float, np.floating)):
        return float(x) if np.isfinite(x) else None
    return x
