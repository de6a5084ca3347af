"""Figures of the critical state up close (SPEC §8): <ν>, <Z>, μ_eff and η against I
coloured by κ with the fit ν = ν_cs − a I^b; the gas and chain measures against N and
over strain; pictures of the chains and gas islands per N. The numbers they draw are
``critical``'s."""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.cm import ScalarMappable
from matplotlib.colors import LogNorm, to_rgba

from .critical import ETA_BAND
from .loading import PAPER
from .plotting import _draw_packing, _mu_color, _new_figure, _save, _wall_positions
from .rheology import I_MAX, KAPPA_MIN

_MU_MARKER = {0.5: "o", 0.0: "s"}


def fig_inertial(rows, fits, static, out_dir, notes, kappa_min=KAPPA_MIN, I_max=I_MAX):
    """Every CFBC run against its inertial number, coloured by kappa (log colour bar):
    (a) <nu> with the fits nu = nu_cs - a I^b on the rigid, dense branch (kappa >=
    kappa_min, I <= I_max) and the static nu_c and the paper's value beside nu_cs,
    (b) <Z>, (c) mu_eff, (d) eta; (e) eta against N, one line per (mu, v); (f) the
    soft-grain correction: <nu> minus the b = 1 fit at the run's I, against kappa."""
    pts = [t for t in rows if np.isfinite(t["I"]) and t["I"] > 0]
    if not pts:
        notes.append("<nu>(I) skipped: no CFBC run with a positive applied N.")
        return None
    kap = np.array([t["kappa"] for t in pts], float)
    norm = LogNorm(vmin=float(np.nanmin(kap)), vmax=max(float(np.nanmax(kap)),
                                                         float(np.nanmin(kap)) * 10))
    fig = _new_figure(16, 10.5, layout="constrained")
    grid = fig.subplots(2, 3)
    axI = [grid[0][0], grid[0][1], grid[0][2], grid[1][0]]
    axN, axK = grid[1][1], grid[1][2]
    for ax in axI[1:]:
        ax.sharex(axI[0])
    mus = sorted({round(t["mu"], 6) for t in pts})
    for mu in mus:
        sel = [t for t in pts if round(t["mu"], 6) == mu]
        I = np.array([t["I"] for t in sel])
        k = np.array([t["kappa"] for t in sel])
        mk = _MU_MARKER.get(mu, "^")
        used = (k >= kappa_min) & (I <= I_max)
        drift = np.array([t.get("steady") is False for t in sel])
        for ax, key, err in ((axI[0], "nu_mean", "nu_sem"), (axI[1], "Z_mean", None),
                             (axI[2], "mu_eff", None), (axI[3], "eta", "eta_err")):
            y = np.array([np.nan if t[key] is None else t[key] for t in sel], float)
            if err:
                ax.errorbar(I, y, yerr=[np.nan if t[err] is None else t[err] for t in sel],
                            fmt="none", ecolor="0.6", lw=0.7, zorder=1)
            for m, lab, kw in ((used, f"mu = {mu:g}: {used.sum()} run(s) within the cuts",
                                dict(edgecolors="k", linewidths=0.9, alpha=1.0)),
                               (~used, f"mu = {mu:g}: {(~used).sum()} run(s) outside them",
                                dict(edgecolors="0.5", linewidths=0.4, alpha=0.55))):
                if (m & np.isfinite(y)).any():
                    ax.scatter(I[m], y[m], c=k[m], norm=norm, cmap="viridis", marker=mk,
                               s=36, zorder=3, label=lab, **kw)
            if (drift & np.isfinite(y)).any():    # still drifting: a white dot
                ax.plot(I[drift], y[drift], mk, color="w", ms=2.5, zorder=5)
        e = fits.get(mu, {})
        for key, ls in (("b1", "-"), ("free", "--")):
            f = e.get(key)
            if f is None:
                continue
            inside = I[used]
            ii = np.geomspace(float(inside.min()) / 1.5, float(inside.max()) * 1.5, 60)
            err = f" ± {f.nu_cs_err:.4f}" if np.isfinite(f.nu_cs_err) else ""
            axI[0].plot(ii, f(ii), ls, color=_mu_color(mu), lw=1.2,
                        label=f"mu = {mu:g}: nu_cs = {f.nu_cs:.4f}{err}, "
                              f"b = {f.b:.2f}" + (" (fixed)" if f.b_fixed else " (free)"))
            axI[0].axhline(f.nu_cs, color=_mu_color(mu), ls=":", lw=0.6)
        f = e.get("b1")
        if f is not None:          # (f) what the rigid-branch law leaves
            nu = np.array([t["nu_mean"] for t in sel])
            axK.scatter(k, nu - f(I), c=[_mu_color(mu)], marker=mk, s=30,
                        edgecolors=np.where(I <= I_max, "k", "0.6"), linewidths=0.6,
                        label=f"mu = {mu:g}")
    for mu, ref in PAPER["cfbc_nu_c"].items():
        if mu in mus:
            axI[0].axhline(ref, color="0.3", ls="-.", lw=0.8,
                           label=f"paper nu_c(mu={mu:g}) = {ref}")
    for mu in mus:
        key = next((kk for kk in ((mu, "all"), (mu, "48x48"), (mu, "24x24"),
                                  (mu, "12x12")) if "power" in static.get(kk, {})), None)
        if key is not None:
            axI[0].axhline(static[key]["power"].nu_c, color=_mu_color(mu),
                           ls=(0, (1, 3)), lw=0.9,
                           label=f"static nu_c(mu={mu:g}, {key[1]}) = "
                                 f"{static[key]['power'].nu_c:.3f}")
    for ax, lab, title in ((axI[0], "steady <nu>", "(a) solid fraction"),
                           (axI[1], "steady <Z>", "(b) coordination number"),
                           (axI[2], "mu_eff = <sigma> / <N>", "(c) effective friction"),
                           (axI[3], "eta", f"(d) spectral slope of sigma, f/gamma_dot in "
                                           f"[{ETA_BAND[0]:g}, {ETA_BAND[1]:g}]")):
        ax.set_xscale("log")
        ax.set_xlabel("inertial number I")
        ax.set_ylabel(lab)
        ax.set_title(title, fontsize=10)
        ax.grid(alpha=0.3)
    lo, hi = axI[0].get_xlim()
    if hi > I_max:                       # the inertial side the fit leaves out
        for ax in axI:
            ax.axvspan(I_max, hi, color="0.93", zorder=0)
        axI[0].set_xlim(lo, hi)
    # (e) eta against N, one line per (mu, v)
    have_eta = [t for t in pts if t["eta"] is not None]
    for mu, v in sorted({(round(t["mu"], 6), t["velocity"]) for t in have_eta}):
        sel = sorted((t for t in have_eta if (round(t["mu"], 6), t["velocity"]) == (mu, v)),
                     key=lambda t: t["N"])
        N = np.array([t["N"] for t in sel])
        y = np.array([t["eta"] for t in sel])
        u = np.unique(N)
        line, = axN.plot(u, [y[N == n].mean() for n in u], "-", marker=_MU_MARKER.get(mu, "^"),
                         ms=4, lw=0.9, label=f"mu = {mu:g}, v = {v:g}")
        axN.plot(N, y, _MU_MARKER.get(mu, "^"), color=line.get_color(), ms=3, alpha=0.35)
    for ax in (axI[3], axN):
        if have_eta:
            for ref in (0.0, -2.0):      # the paper's white and f^-2 spectra
                ax.axhline(ref, color="0.5", ls=":", lw=0.8)
        else:
            ax.text(0.5, 0.5, "no run resolves the band\n(steady part too short)",
                    transform=ax.transAxes, ha="center", va="center", fontsize=8,
                    color="0.3")
    axN.set_xscale("log")
    if not have_eta:
        n_all = np.array([t["N"] for t in pts])
        axN.set_xlim(n_all.min() / 2, n_all.max() * 2)
    axN.set_xlabel("applied normal stress N")
    axN.set_ylabel("eta")
    axN.set_title("(e) spectral slope against N (dotted: the paper's 0 and -2)", fontsize=10)
    axN.grid(alpha=0.3)
    if axN.get_legend_handles_labels()[0]:
        axN.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2,
                   frameon=False)
    axK.set_xscale("log")
    axK.axvline(kappa_min, color="0.5", ls="--", lw=0.8)
    axK.axhline(0.0, color="0.5", lw=0.6)
    axK.set_xlabel("stiffness number kappa = k_n / N")
    axK.set_ylabel("<nu> - (nu_cs - a I)")
    axK.set_title(f"(f) soft-grain correction (dashed: kappa = {kappa_min:g}; grey edge: "
                  f"I > {I_max:g})", fontsize=10)
    axK.grid(alpha=0.3)
    if not axK.collections:
        axK.text(0.5, 0.5, "no b = 1 fit", transform=axK.transAxes, ha="center",
                 va="center", fontsize=8, color="0.3")
    axI[0].legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2,
                  frameon=False)
    fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), ax=[axI[0], axI[1], axI[2]],
                 label="stiffness number kappa = k_n / N", shrink=0.9)
    fig.suptitle(f"CFBC: every run against its inertial number, colour: kappa; fits of "
                 f"nu = nu_cs - a I^b on kappa >= {kappa_min:g} and I <= {I_max:g} (solid: "
                 "b = 1, dashed: b free)\nblack-edged points: within the cuts; shaded: "
                 f"I > {I_max:g}; white dot: nu still drifting", fontsize=10)
    return _save(fig, Path(out_dir) / "fig5_inertial.png")


def fig_gas_measures(cf_rows, cv_rows, out_dir, notes):
    """Run means of the gas and chain measures against N (CFBC, one line per (mu, v)),
    and the same measures over strain for the CVBC runs (first seed of each nu):
    spatial coexistence against temporal."""
    cf = [t for t in cf_rows if t.get("chains")]
    cv = [t for t in cv_rows if t.get("_snaps")]
    if not cf and not cv:
        notes.append("Gas and chain figure skipped: no shear run with contact snapshots.")
        return None
    nrow = (1 if cf else 0) + (1 if cv else 0)
    fig = _new_figure(19, 4.3 * nrow + 0.5, layout="constrained")
    axes = np.atleast_2d(fig.subplots(nrow, 4, squeeze=False))
    r = 0
    keys = (("gas_fraction", "gas fraction"), ("island_size_mean", "mean island size "
                                                                    "(grains)"),
            ("spanning_fraction", "spanning fraction"))
    if cf:
        groups = sorted({(round(t["mu"], 6), t["velocity"]) for t in cf})
        for g, (mu, v) in enumerate(groups):
            sel = sorted((t for t in cf if (round(t["mu"], 6), t["velocity"]) == (mu, v)),
                         key=lambda t: t["N"])
            for ax, (key, _) in zip(axes[r], keys):
                N = np.array([t["N"] for t in sel])
                y = np.array([t["chains"][key] for t in sel])
                # one point per run; the line through the means over seeds
                u = np.unique(N)
                ym = np.array([y[N == n].mean() for n in u])
                line, = ax.plot(u, ym, "-", marker=_MU_MARKER.get(mu, "^"), ms=4, lw=0.9,
                                label=f"mu = {mu:g}, v = {v:g}")
                ax.plot(N, y, _MU_MARKER.get(mu, "^"), color=line.get_color(), ms=3,
                        alpha=0.35)
        for ax, (_, lab) in zip(axes[r], keys):
            ax.set_xscale("log")
            ax.set_xlabel("applied normal stress N")
            ax.set_ylabel(lab)
            ax.set_title(f"CFBC: {lab} (run means over snapshots)", fontsize=9)
            ax.grid(alpha=0.3)
        axes[r][1].set_yscale("log")        # from single rattlers to the whole layer
        axes[r][2].set_ylim(-0.05, 1.05)
        axes[r][2].legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16),
                          ncol=2, frameon=False)
        mu, v, sel = _main_group(cf)
        for n in sorted({t["N"] for t in sel}):
            _size_distribution(axes[r][3], [t for t in sel if t["N"] == n], f"N = {n:g}")
        _size_axes(axes[r][3], f"CFBC mu = {mu:g}, v = {v:g}: island sizes")
        r += 1
    if cv:
        nus = sorted({round(t["nu_mean"], 3) for t in cv})
        for n in nus:
            t = min((t for t in cv if round(t["nu_mean"], 3) == n),
                    key=lambda t: (t["velocity"], t["seed"]))
            x = t["_snap_strain"]
            snaps = [c for _, _, c in t["_snaps"]]
            axes[r][0].plot(x, [c.gas_fraction for c in snaps], ".-", lw=0.8)
            axes[r][1].plot(x, [c.island_mean for c in snaps], ".-", lw=0.8)
            axes[r][2].plot(x, [float(c.spanning) for c in snaps], ".-", lw=0.8,
                            drawstyle="steps-mid",
                            label=f"nu = {n:.3f} (v = {t['velocity']:g}, seed {t['seed']})")
        for ax, (_, lab) in zip(axes[r], keys):
            ax.set_xlabel("strain")
            ax.set_ylabel(lab.replace("fraction", "") if ax is axes[r][2] else lab)
            ax.set_title(f"CVBC: {lab.replace('spanning fraction', 'spanning (1) or not')}"
                         " per snapshot", fontsize=9)
            ax.grid(alpha=0.3)
        axes[r][1].set_yscale("log")
        axes[r][2].set_ylim(-0.1, 1.1)
        axes[r][2].set_ylabel("spanning")
        axes[r][2].legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.16),
                          ncol=2, frameon=False)
        for n in nus:
            t = min((t for t in cv if round(t["nu_mean"], 3) == n),
                    key=lambda t: (t["velocity"], t["seed"]))
            _size_distribution(axes[r][3], [t], f"nu = {n:.3f}")
        _size_axes(axes[r][3], "CVBC: island sizes (the runs drawn left)")
    fig.suptitle("Gas and chains (SPEC §8): load-bearing contacts fn > 0.1 N d and lasting "
                 "> 2 t_col; gas grains have none, chain grains two or more; islands: "
                 "gas grains joined by Laguerre neighbours", fontsize=10)
    return _save(fig, Path(out_dir) / "fig6_gas_chains.png")


def _main_group(rows):
    """(mu, v, rows) of the CFBC runs pictured per N: mu = 0.5 if present, and the
    velocity with the most applied stresses (the lowest on a tie)."""
    mus = {round(t["mu"], 6) for t in rows}
    mu = 0.5 if 0.5 in mus else sorted(mus)[-1]
    rows = [t for t in rows if round(t["mu"], 6) == mu]
    nv = {}
    for t in rows:
        nv.setdefault(t["velocity"], set()).add(t["N"])
    v = min(nv, key=lambda u: (-len(nv[u]), u))
    return mu, v, [t for t in rows if t["velocity"] == v]


def _size_distribution(ax, rows, label):
    """The size distribution of the islands, pooled over the runs' snapshots."""
    dist, snaps = {}, 0
    for t in rows:
        c = t.get("chains") or {}
        snaps += c.get("snapshots", 0)
        for k, m in c.get("island_size_distribution", {}).items():
            dist[k] = dist.get(k, 0) + m
    if not dist or not snaps:
        return
    k = np.array(sorted(dist))
    m = np.array([dist[x] for x in k], float)
    # octave bins [2^j, 2^(j+1)): islands per snapshot and per unit size, at the bin's
    # geometric centre, so the sparse tail reads as a curve
    j = np.floor(np.log2(k)).astype(int)
    u = np.unique(j)
    per = np.array([m[j == b].sum() for b in u]) / snaps / (2.0 ** u)
    ax.plot(2.0 ** (u + 0.5), per, "o-", lw=0.9, ms=3.5, label=label)


def _size_axes(ax, title):
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("island size s (grains)")
    ax.set_ylabel("islands per snapshot per unit size")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0), frameon=False)


def _island_faces(c):
    """Face colours: gas islands in cycling pastel colours, one-contact grains pale
    yellow, chain grains grey."""
    base = np.array([to_rgba(x) for x in (
        "#a6cee3", "#b2df8a", "#fb9a99", "#fdbf6f", "#cab2d6", "#8dd3c7", "#bebada",
        "#fb8072", "#80b1d3", "#fdb462", "#b3de69", "#fccde5", "#bc80bd")])
    face = np.tile(np.array(to_rgba("0.80")), (c.cls.size, 1))
    face[c.cls == 1] = to_rgba("#f4f1d0")
    g = c.label >= 0
    face[g] = base[c.label[g] % len(base)]
    return face


def fig_islands(cf_rows, runs, out_dir, notes, max_panels=6):
    """A picture per applied N (CFBC, lowest v, mu = 0.5 preferred, lowest seed): the
    snapshot whose gas fraction is nearest the run's mean, contacts drawn as in Fig. 4,
    gas islands shaded (one colour per island), chain grains grey."""
    cands = [t for t in cf_rows if t.get("_snaps")]
    if not cands:
        notes.append("Gas-island pictures skipped: no CFBC run with contact snapshots in "
                     "its shear stage.")
        return None, []
    mu, v, cands = _main_group(cands)
    by_n = {}
    for t in sorted(cands, key=lambda t: t["seed"]):
        by_n.setdefault(t["N"], t)
    chosen = [by_n[n] for n in sorted(by_n)]
    if len(chosen) > max_panels:     # spread over the range
        idx = np.unique(np.round(np.linspace(0, len(chosen) - 1, max_panels)).astype(int))
        chosen = [chosen[i] for i in idx]
    by_path = {r.path: r for r in runs}
    ncol = min(3, len(chosen))
    nrow = -(-len(chosen) // ncol)
    # panels as tall as the layer is against its length, plus room for titles and labels
    info0 = by_path[chosen[0]["path"]]
    w = info0.run.walls
    aspect = 1.0
    if w:
        aspect = (float(np.ptp(w["y"])) + 1.0) / float(w["length"][0])
    fig = _new_figure(max(5.0 * ncol, 7.0), nrow * (4.4 * aspect + 1.3) + 0.8,
                      layout="constrained")
    axes = np.atleast_1d(fig.subplots(nrow, ncol, squeeze=False).ravel())
    meta = []
    for ax, t in zip(axes, chosen):
        info = by_path[t["path"]]
        gm = t["chains"]["gas_fraction"]
        step, k, c = min(t["_snaps"], key=lambda q: abs(q[2].gas_fraction - gm))
        snap = info.run.snapshot(step)
        fn = snap["fn"][snap["fn"] > 0]
        fn_ref = float(fn.max()) if fn.size else 1.0
        walls = _wall_positions(info, k, "shear_cfbc")
        title = (f"N = {t['N']:g}, I = {t['I']:.2g}, kappa = {t['kappa']:.0e}\n"
                 f"gas {c.gas_fraction:.2f}, {c.islands} islands (largest {c.island_max}), "
                 f"{'spanning' if c.spanning else 'not spanning'}"
                 f"{'' if c.lasting else ' (force only)'}")
        _draw_packing(ax, snap, walls, fn_ref, title, face=_island_faces(c))
        meta.append({"run": t["path"], "N": t["N"], "step": int(step),
                     "gas_fraction": c.gas_fraction, "islands": c.islands,
                     "spanning": c.spanning})
    for ax in axes[len(chosen):]:
        ax.set_visible(False)
    fig.suptitle(f"Chains and gas islands, CFBC {by_path[chosen[0]['path']].size_label}, "
                 f"mu = {mu:g}, v = {v:g}; line width ∝ fn / panel's max fn\ngas grains "
                 "coloured by island, grains with one load-bearing contact pale, chain "
                 "grains grey", fontsize=9)
    return _save(fig, Path(out_dir) / "fig7_gas_islands.png"), meta
