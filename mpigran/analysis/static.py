"""Fig. 2: static Z, N, G against nu with the power-law and jump fits."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .fits import bootstrap, fit_jump, fit_power_law, fit_proportional
from .loading import PAPER
from .plotting import _SIZE_MARKER, _mu_color, _new_figure, _save
from .tables import _group_mean


def _z_fits(nu, Z, n_boot):
    """Power-law and jump fits of one Z variant (with bootstraps): dict."""
    e = {}
    ok = np.isfinite(Z)
    nu, Z = nu[ok], Z[ok]
    for key, fn in (("power", fit_power_law), ("jump", fit_jump)):
        try:
            f = fn(nu, Z)
            f.boot = bootstrap(fn, nu, Z, n_boot=n_boot, polish=False) if n_boot else {}
            e[key] = f
        except ValueError as err:
            e[key + "_error"] = str(err)
    return e


def static_fits(rows, n_boot=100):
    """Fits per (mu, size) and pooled per mu over sizes: {(mu, size or "all"): entry}.

    entry: n, n_nu, seeds; "power" and "jump" fits of Z (the paper's, end of relax);
    "N_prop" = (c, err, R²) of N = c Z (nu - nu_c)_+ and "G_prop" of G = b Z, with nu_c of
    the power law; "alt": {"Z_step" | "Z_rigid" | "Z_nr": {"power", "jump"}} the same fits
    of the other coordination measures."""
    out = {}
    keys = sorted({(r["mu"], r["size"]) for r in rows})
    mus = sorted({k[0] for k in keys})
    for mu, size in keys + [(m, "all") for m in mus]:
        sel = [r for r in rows if r["mu"] == mu and (size == "all" or r["size"] == size)]
        if size == "all" and len({r["size"] for r in sel}) < 2:
            continue
        col = {k: np.array([r.get(k, np.nan) for r in sel], float)
               for k in ("nu", "Z", "Z_step", "Z_rigid", "Z_nr", "N", "G")}
        nu = col["nu"]
        entry = {"n": len(sel), "n_nu": np.unique(np.round(nu, 6)).size,
                 "seeds": len({r["seed"] for r in sel})}
        entry.update(_z_fits(nu, col["Z"], n_boot))
        if "power" in entry:
            pw = entry["power"]
            entry["N_prop"] = fit_proportional(col["Z"] * np.clip(nu - pw.nu_c, 0, None),
                                               col["N"])
        entry["G_prop"] = fit_proportional(col["Z"], col["G"])
        entry["alt"] = {k: _z_fits(nu, col[k], n_boot)
                        for k in ("Z_step", "Z_rigid", "Z_nr")
                        if np.isfinite(col[k]).sum() >= 4}
        out[(mu, size)] = entry
    return out


def fig_static(rows, fits, out_dir, notes):
    if not rows:
        notes.append("Fig. 2 skipped: no static sweep runs (relax / step_strain results).")
        return None
    fig = _new_figure(13, 11.5, layout="constrained")
    (axZ, axN), (axG, axA) = fig.subplots(2, 2)
    groups = sorted({(r["mu"], r["size"]) for r in rows})
    for mu, size in groups:
        sel = [r for r in rows if r["mu"] == mu and r["size"] == size]
        nu = np.array([r["nu"] for r in sel])
        col = _mu_color(mu)
        mk = _SIZE_MARKER.get(size, "^")
        nseed = len({r["seed"] for r in sel})
        for ax, key in ((axZ, "Z"), (axN, "N"), (axG, "G"), (axA, "Z_step"),
                        (axA, "Z_nr")):
            u, m, s, c = _group_mean(nu, [r[key] for r in sel])
            ok = np.isfinite(m)
            if not ok.any():
                continue
            hollow = key == "Z_nr"
            lab = f"mu = {mu:g}, {size} ({nseed} seeds)"
            if ax is axA:
                lab = f"{'Z_nr' if hollow else 'Z after step'}: " + lab
            ax.errorbar(u[ok], m[ok], yerr=s[ok], fmt=mk, color=col, ms=5, capsize=2,
                        mfc="none" if hollow else col, lw=0.8, alpha=0.9, label=lab)
    nus = np.array([r["nu"] for r in rows])
    grid = np.linspace(nus.min() - 0.005, nus.max() + 0.005, 800)
    for mu in sorted({g[0] for g in groups}):
        sizes = sorted({g[1] for g in groups if g[0] == mu})
        key = (mu, "all") if (mu, "all") in fits else (mu, sizes[0])
        e = fits.get(key, {})
        col = _mu_color(mu)
        tag = "" if key[1] == "all" else f" ({key[1]})"
        if "power" in e:
            pw = e["power"]
            axZ.plot(grid, pw(grid), "-", color=col, lw=1.3,
                     label=f"A(nu-nu_c)^alpha{tag}: nu_c={pw.nu_c:.3f}, "
                           f"alpha={pw.alpha:.2f}")
            c = e.get("N_prop", (np.nan,))[0]
            if np.isfinite(c):
                axN.plot(grid, c * pw(grid) * np.clip(grid - pw.nu_c, 0, None), "-",
                         color=col, lw=1.3, label=f"N = {c:.3g} Z (nu - nu_c){tag}")
            b = e["G_prop"][0]
            if np.isfinite(b):
                axG.plot(grid, b * pw(grid), "-", color=col, lw=1.3,
                         label=f"G = {b:.3g} Z{tag}")
        if "jump" in e:
            jp = e["jump"]
            axZ.plot(grid, jp(grid), "--", color=col, lw=1.0,
                     label=f"Z_c + A(nu-nu_c)^alpha{tag}: nu_c={jp.nu_c:.3f}, "
                           f"Z_c={jp.Z_c:.2f}")
        alt = e.get("alt", {}).get("Z_step", {})
        if "jump" in alt:
            jp = alt["jump"]
            axA.plot(grid, jp(grid), "--", color=col, lw=1.0,
                     label=f"jump fit of Z after step{tag}: nu_c={jp.nu_c:.3f}")
    for mu, ref in PAPER["static"].items():
        if any(abs(g[0] - mu) < 1e-9 for g in groups):
            for ax in (axZ, axA):
                ax.axvline(ref["nu_c"][0], color=_mu_color(mu), ls=":", lw=0.8)
    axZ.set_ylabel("Z (contacts per interior grain)")
    axN.set_ylabel("N (normal force per length on the walls)")
    axG.set_ylabel("G = delta sigma / eps")
    axA.set_ylabel("Z")
    for ax, t in ((axZ, "(a) coordination number at the end of relax"),
                  (axN, "(b) normal stress"), (axG, "(c) shear modulus"),
                  (axA, "(d) Z after the step strain; Z_nr (hollow)")):
        ax.set_xlabel("solid fraction nu")
        ax.set_title(t, fontsize=10)
        ax.grid(alpha=0.3)
        if ax.get_legend_handles_labels()[0]:
            # below the axes: with several sizes and both mu the entries would cover
            # the points
            ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.13), ncol=2,
                      frameon=False)
    for ax in (axZ, axA):
        ax.text(0.01, 0.98, "dotted: the paper's nu_c", transform=ax.transAxes, ha="left",
                va="top", fontsize=7, color="0.3")
    fig.suptitle("Static packings after compaction and relaxation (CVBC); error bars: "
                 "std over seeds", fontsize=10)
    return _save(fig, Path(out_dir) / "fig2_static.png")
