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
from .plotting import (_draw_packing, _ledger_hint, _mu_color, _new_figure, _save,
                       _wall_positions, group_colors, nu_key, nu_text)
from .rheology import I_MAX, KAPPA_MIN

_MU_MARKER = {0.5: "o", 0.0: "s"}


def _by_point(sel, key):
    """The runs of one mu grouped by (v, N): per point the mean I, kappa, the mean of
    ``key`` over the seeds that have it, its standard error (NaN with one seed), the
    seed count, and whether the point lies within the fit's cuts (decided by the
    caller). Returns a dict of arrays, one entry per (v, N), sorted by I."""
    groups = {}
    for t in sel:
        groups.setdefault((t["velocity"], t["N"]), []).append(t)
    out = {"I": [], "kappa": [], "y": [], "sem": [], "n": [], "v": [], "N": [],
           "drift": []}
    for (v, N), ts in groups.items():
        y = np.array([np.nan if t[key] is None else t[key] for t in ts], float)
        y = y[np.isfinite(y)]
        out["I"].append(float(np.mean([t["I"] for t in ts])))
        out["kappa"].append(float(np.mean([t["kappa"] for t in ts])))
        out["y"].append(float(y.mean()) if y.size else np.nan)
        out["sem"].append(float(y.std(ddof=1) / np.sqrt(y.size)) if y.size > 1 else np.nan)
        out["n"].append(int(y.size))
        out["v"].append(v)
        out["N"].append(N)
        out["drift"].append(sum(t.get("steady") is False for t in ts) > len(ts) / 2)
    order = np.argsort(out["I"])
    return {k: np.asarray(x)[order] for k, x in out.items()}


def _off_scale(ax, x, y, lo, color="0.3"):
    """Points below the lower y limit ``lo``: a marker on the bottom edge and one note
    of their values (lowest first), so the dense branch keeps the panel's height."""
    below = np.isfinite(y) & (y < lo)
    if not below.any():
        return
    ax.plot(x[below], np.full(below.sum(), lo), "v", color=color, ms=5, clip_on=False,
            zorder=6)
    vals = ", ".join(f"{q:.2f}" for q in np.sort(y[below]))
    ax.text(0.98, 0.03, f"below the axis (▼): {vals}", transform=ax.transAxes,
            ha="right", va="bottom", fontsize=7, color=color)


def fig_inertial(rows, fits, static, out_dir, notes, kappa_min=KAPPA_MIN, I_max=I_MAX):
    """Every CFBC (v, N) point against its inertial number, coloured by kappa (log colour
    bar), the mean over seeds bold and each seed faint behind it:
    (a) <nu> with the fits nu = nu_cs - a I^b on the rigid, dense branch (kappa >=
    kappa_min, I <= I_max) and the static nu_c and the paper's value beside nu_cs (the
    decompacted gas branch below the axis, its values noted), (b) <Z>, (c) mu_eff,
    (d) eta; (e) eta against N, one line per (mu, v); (f) the soft-grain correction:
    <nu> minus the b = 1 fit at the run's I, against kappa, for the runs with I <= I_max.
    One legend under the panels."""
    pts = [t for t in rows if np.isfinite(t["I"]) and t["I"] > 0]
    if not pts:
        notes.append("<nu>(I) skipped: no CFBC run with a positive applied N.")
        return None
    kap = np.array([t["kappa"] for t in pts], float)
    norm = LogNorm(vmin=float(np.nanmin(kap)), vmax=max(float(np.nanmax(kap)),
                                                         float(np.nanmin(kap)) * 10))
    fig = _new_figure(16, 11.5, layout="constrained")
    fig.get_layout_engine().set(h_pad=0.12)
    grid = fig.subplots(2, 3)
    axI = [grid[0][0], grid[0][1], grid[0][2], grid[1][0]]
    axN, axK = grid[1][1], grid[1][2]
    for ax in axI[1:]:
        ax.sharex(axI[0])
    mus = sorted({round(t["mu"], 6) for t in pts})
    colors = group_colors({(round(t["mu"], 6), t["velocity"]) for t in pts})
    handles = []
    dense = [t["nu_mean"] for t in pts if t["I"] <= I_max and np.isfinite(t["nu_mean"])]
    nu_lo = (min(dense) - 0.012) if dense else None
    for mu in mus:
        sel = [t for t in pts if round(t["mu"], 6) == mu]
        mk = _MU_MARKER.get(mu, "^")
        for ax, key, err in ((axI[0], "nu_mean", "nu_sem"), (axI[1], "Z_mean", None),
                             (axI[2], "mu_eff", None), (axI[3], "eta", "eta_err")):
            # each seed faint
            I = np.array([t["I"] for t in sel])
            y = np.array([np.nan if t[key] is None else t[key] for t in sel], float)
            ax.scatter(I, y, c=[t["kappa"] for t in sel], norm=norm, cmap="viridis",
                       marker=mk, s=12, alpha=0.35, linewidths=0, zorder=2)
            # the mean over seeds, black-edged within the fit's cuts
            g = _by_point(sel, key)
            used = (g["kappa"] >= kappa_min) & (g["I"] <= I_max)
            ax.errorbar(g["I"], g["y"], yerr=g["sem"], fmt="none", ecolor="0.45", lw=0.8,
                        zorder=1)
            for m, kw in ((used, dict(edgecolors="k", linewidths=1.0)),
                          (~used, dict(edgecolors="0.55", linewidths=0.5))):
                if (m & np.isfinite(g["y"])).any():
                    h = ax.scatter(g["I"][m], g["y"][m], c=g["kappa"][m], norm=norm,
                                   cmap="viridis", marker=mk, s=42, zorder=3, **kw)
                    if ax is axI[0]:
                        h.set_label(f"mu = {mu:g}: {int(m.sum())} (v, N) point(s) "
                                    + ("within the cuts" if m is used else "outside them"))
                        handles.append(h)
            if g["drift"].any():      # most seeds still drifting: a white dot
                ax.plot(g["I"][g["drift"]], g["y"][g["drift"]], mk, color="w", ms=2.5,
                        zorder=5)
            if ax is axI[0] and nu_lo is not None:
                _off_scale(ax, g["I"], g["y"], nu_lo)
        e = fits.get(mu, {})
        I = np.array([t["I"] for t in sel])
        k = np.array([t["kappa"] for t in sel])
        used = (k >= kappa_min) & (I <= I_max)
        for key, ls in (("b1", "-"), ("free", "--")):
            f = e.get(key)
            if f is None or not used.any():
                continue
            inside = I[used]
            ii = np.geomspace(float(inside.min()) / 1.5, float(inside.max()) * 1.5, 60)
            err = f" ± {f.nu_cs_err:.4f}" if np.isfinite(f.nu_cs_err) else ""
            h, = axI[0].plot(ii, f(ii), ls, color=_mu_color(mu), lw=1.3,
                             label=f"mu = {mu:g}: nu_cs = {f.nu_cs:.4f}{err}, b = {f.b:.2f}"
                                   + (" (fixed)" if f.b_fixed else f" ± {f.b_err:.2f} (free)"))
            handles.append(h)
        f = e.get("b1")
        if f is not None:          # (f) what the rigid-branch law leaves
            rig = I <= I_max
            nu = np.array([t["nu_mean"] for t in sel])
            axK.scatter(k[rig], (nu - f(I))[rig], c=[_mu_color(mu)], marker=mk, s=12,
                        alpha=0.35, linewidths=0)
            g = _by_point([t for t in sel if t["I"] <= I_max], "nu_mean")
            axK.errorbar(g["kappa"], g["y"] - f(g["I"]), yerr=g["sem"], fmt=mk,
                         color=_mu_color(mu), mec="k", mew=0.6, ms=6, lw=0.8,
                         label=f"mu = {mu:g}")
    for mu, ref in PAPER["cfbc_nu_c"].items():
        if mu in mus:
            handles.append(axI[0].axhline(ref, color=_mu_color(mu), ls="-.", lw=0.9,
                                          label=f"paper nu_c(mu={mu:g}) = {ref}"))
    for mu in mus:
        key = next((kk for kk in ((mu, "all"), (mu, "48x48"), (mu, "24x24"),
                                  (mu, "12x12")) if "power" in static.get(kk, {})), None)
        if key is not None:
            handles.append(axI[0].axhline(
                static[key]["power"].nu_c, color=_mu_color(mu), ls=(0, (1, 2)), lw=1.1,
                label=f"static nu_c(mu={mu:g}, {key[1]}) = {static[key]['power'].nu_c:.3f}"))
    if nu_lo is not None:
        nu_hi = max(t["nu_mean"] for t in pts if np.isfinite(t["nu_mean"])) + 0.008
        axI[0].set_ylim(nu_lo, nu_hi)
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
        col = colors[(mu, v)]
        h, = axN.plot(u, [y[N == n].mean() for n in u], "-" if mu else "--",
                      marker=_MU_MARKER.get(mu, "^"), color=col, ms=4.5,
                      lw=1.8 if v == min(t["velocity"] for t in have_eta) else 1.0,
                      label=f"(e): mu = {mu:g}, v = {v:g}")
        axN.plot(N, y, _MU_MARKER.get(mu, "^"), color=col, ms=3, alpha=0.3)
        handles.append(h)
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
    axN.set_title("(e) spectral slope against N\n(dotted: the paper's 0 and -2; bold: "
                  "the slowest v)", fontsize=10)
    axN.grid(alpha=0.3)
    axK.set_xscale("log")
    axK.axvline(kappa_min, color="0.5", ls="--", lw=0.8)
    axK.axhline(0.0, color="0.5", lw=0.6)
    axK.set_xlabel("stiffness number kappa = k_n / N")
    axK.set_ylabel("<nu> - (nu_cs - a I)")
    axK.set_title(f"(f) soft-grain correction, runs with I <= {I_max:g}\n(dashed: "
                  f"kappa = {kappa_min:g}; colour: mu)", fontsize=10)
    axK.grid(alpha=0.3)
    if not axK.collections and not axK.lines:
        axK.text(0.5, 0.5, "no b = 1 fit", transform=axK.transAxes, ha="center",
                 va="center", fontsize=8, color="0.3")
    fig.colorbar(ScalarMappable(norm=norm, cmap="viridis"), ax=[axI[0], axI[1], axI[2]],
                 label="stiffness number kappa = k_n / N", shrink=0.9)
    fig.legend(handles=handles, loc="outside lower center", ncol=4, fontsize=7.5,
               frameon=False)
    fig.suptitle(f"CFBC: each (v, N) against its inertial number, mean over seeds (each "
                 f"seed faint), colour: kappa; fits of nu = nu_cs - a I^b on kappa >= "
                 f"{kappa_min:g} and I <= {I_max:g} (solid: b = 1, dashed: b free)\n"
                 f"black-edged: within the cuts; shaded: I > {I_max:g}; white dot: nu "
                 "still drifting", fontsize=10)
    return _save(fig, Path(out_dir) / "fig5_inertial.png")


_GAS_KEYS = (("gas_fraction", "gas fraction"), ("islands_mean", "gas islands per snapshot"),
             ("island_size_mean", "mean island size (grains)"),
             ("spanning_fraction", "spanning fraction"))


def _cfbc_lines(ax, cf, key, x_key, colors, v_bold):
    """One line per (mu, v) through the means over seeds of ``key`` against ``x_key``
    (``N`` or ``I``), each run a faint point."""
    for mu, v in sorted(colors):
        sel = sorted((t for t in cf if (round(t["mu"], 6), t["velocity"]) == (mu, v)),
                     key=lambda t: t["N"])
        if not sel:
            continue
        N = np.array([t["N"] for t in sel])
        x = np.array([t[x_key] for t in sel], float)
        y = np.array([t["chains"][key] for t in sel], float)
        u = np.unique(N)
        xm = np.array([x[N == n].mean() for n in u])
        ym = np.array([y[N == n].mean() for n in u])
        col = colors[(mu, v)]
        mk = _MU_MARKER.get(mu, "^")
        ax.plot(xm, ym, "-" if mu else "--", marker=mk, color=col, ms=4.5,
                lw=2.0 if (mu, v) == v_bold else 1.0, label=f"mu = {mu:g}, v = {v:g}")
        ax.plot(x, y, mk, color=col, ms=3, alpha=0.3)


def _cvbc_reference(cf, cv):
    """The CFBC run that pictures spatial coexistence beside the CVBC runs: same mu and
    v as the first CVBC run, spanning in every snapshot, its <nu> nearest the CVBC
    runs' mean (lowest seed); None without one."""
    if not cf or not cv:
        return None
    mu, v = round(cv[0]["mu"], 6), cv[0]["velocity"]
    nu = float(np.mean([t["nu_mean"] for t in cv]))
    cands = [t for t in cf if round(t["mu"], 6) == mu and t["velocity"] == v
             and t.get("chains_series") and t["chains"].get("spanning_fraction") == 1.0]
    if not cands:
        return None
    return min(cands, key=lambda t: (round(abs(t["nu_mean"] - nu), 4), t["seed"]))


def fig_gas_measures(cf_rows, cv_rows, out_dir, notes):
    """The gas and chain measures (gas fraction, islands per snapshot, mean island size,
    spanning fraction) of the CFBC runs against N and against I (run means over their snapshots, one line
    per (mu, v), each run faint, the slowest v of mu = 0.5 bold) with the island-size
    distribution per N at that v; and, for the CVBC runs (first seed of each nu), the
    same measures snapshot by snapshot over strain beside a CFBC layer at the same v
    that spans in every snapshot: temporal coexistence against spatial."""
    cf = [t for t in cf_rows if t.get("chains")]
    cv = [t for t in cv_rows if t.get("chains_series")]
    if not cf and not cv:
        notes.append("Gas and chain figure skipped: no shear run with contact snapshots.")
        return None
    nrow = (2 if cf else 0) + (1 if cv else 0)
    fig = _new_figure(23, 4.0 * nrow + 0.9, layout="constrained")
    fig.get_layout_engine().set(h_pad=0.12)      # a row's x labels clear the next titles
    axes = np.atleast_2d(fig.subplots(nrow, 5, squeeze=False))
    r = 0
    if cf:
        colors = group_colors({(round(t["mu"], 6), t["velocity"]) for t in cf})
        mu0, v0, sel0 = _main_group(cf)
        for row, x_key, xlab in ((0, "N", "applied normal stress N"),
                                 (1, "I", "inertial number I")):
            for ax, (key, lab) in zip(axes[row], _GAS_KEYS):
                _cfbc_lines(ax, cf, key, x_key, colors, (mu0, v0))
                ax.set_xscale("log")
                ax.set_xlabel(xlab)
                ax.set_ylabel(lab)
                ax.set_title(f"CFBC: {lab} against {x_key}", fontsize=9)
                ax.grid(alpha=0.3)
            axes[row][2].set_yscale("log")     # from single rattlers to the whole layer
            axes[row][3].set_ylim(-0.05, 1.05)
        for ax in axes[1][:4]:
            ax.axvline(I_MAX, color="0.5", ls=":", lw=0.8)
        for n in sorted({t["N"] for t in sel0}):
            _size_distribution(axes[0][4], [t for t in sel0 if t["N"] == n], f"N = {n:g}")
        _size_axes(axes[0][4], f"CFBC mu = {mu0:g}, v = {v0:g}: island sizes")
        # the (mu, v) legend of both CFBC rows, in the free fourth panel
        leg = axes[1][4]
        leg.axis("off")
        h, lab = axes[0][0].get_legend_handles_labels()
        leg.legend(h, lab, loc="center left", fontsize=8, frameon=False, ncol=1,
                   title="CFBC: mean over seeds (faint: each run);\nbold: the v of the "
                         "island sizes; dotted: I = 0.1", title_fontsize=8)
        r = 2
    if cv:
        ref = _cvbc_reference(cf, cv)
        nus = sorted({nu_key(t["nu_mean"]) for t in cv})
        drawn = []
        for n in nus:
            t = min((t for t in cv if nu_key(t["nu_mean"]) == n),
                    key=lambda t: (t["velocity"], t["seed"]))
            drawn.append((t, f"CVBC nu = {nu_text(n)} (v = {t['velocity']:g}, seed "
                             f"{t['seed']})", None))
        if ref is not None:
            drawn.append((ref, f"CFBC N = {ref['N']:g} (v = {ref['velocity']:g}, seed "
                               f"{ref['seed']}, <nu> = {ref['nu_mean']:.4f})", "k"))
        aG, aN, aS, aB, aD = axes[r]
        for k, (t, lab, col) in enumerate(drawn):
            cs = t["chains_series"]
            x = np.asarray(cs["strain"], float)
            kw = dict(lw=1.4 if col else 0.8, ms=2.5, color=col or f"C{k}",
                      zorder=4 if col else 3)
            aG.plot(x, cs["gas_fraction"], ".-", label=lab, **kw)
            aN.plot(x, cs["islands"], ".-", **kw)
            aS.plot(x, cs["island_size_mean"], ".-", **kw)
            # spanning as a bar code, one lane per run: filled where the snapshot spans
            span = np.asarray(cs["spanning"], bool)
            if x.size:
                edges = np.r_[x[0], 0.5 * (x[1:] + x[:-1]), x[-1]]
                lane = len(drawn) - 1 - k
                aB.broken_barh([(edges[i], edges[i + 1] - edges[i])
                                for i in np.flatnonzero(span)], (lane + 0.1, 0.8),
                               color=kw["color"])
            _size_distribution(aD, [t], lab.split(" (")[0], color=kw["color"])
        aG.set_ylim(-0.02, 1.02)
        aS.set_yscale("log")
        aB.set_yticks([len(drawn) - 1 - k + 0.5 for k in range(len(drawn))],
                      [lab.split(" (")[0] for _, lab, _ in drawn], fontsize=7)
        aB.set_ylim(0, len(drawn))
        for ax, lab in ((aG, "gas fraction"), (aN, "gas islands"),
                        (aS, "mean island size (grains)"),
                        (aB, None)):
            ax.set_xlabel("strain")
            if lab:
                ax.set_ylabel(lab)
            ax.grid(alpha=0.3, axis="x" if ax is aB else "both")
        aG.set_title("gas fraction per snapshot", fontsize=9)
        aN.set_title("gas islands per snapshot", fontsize=9)
        aS.set_title("mean island size per snapshot", fontsize=9)
        aB.set_title("spanning snapshots (filled: a load-bearing path joins the walls)",
                     fontsize=9)
        _size_axes(aD, "island sizes (the runs drawn left)", legend=False)
        aD.legend(*aG.get_legend_handles_labels(), fontsize=7, loc="upper left",
                  bbox_to_anchor=(1.02, 1.0), frameon=False,
                  title="temporal (CVBC) against\nspatial (CFBC) coexistence",
                  title_fontsize=8)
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


def _size_distribution(ax, rows, label, color=None):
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
    ax.plot(2.0 ** (u + 0.5), per, "o-", lw=0.9, ms=3.5, label=label, color=color)


def _size_axes(ax, title, legend=True):
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("island size s (grains)")
    ax.set_ylabel("islands per snapshot per unit size")
    ax.set_title(title, fontsize=9)
    ax.grid(alpha=0.3)
    if legend and ax.get_legend_handles_labels()[0]:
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
                     "its shear stage." + _ledger_hint(runs, "shear_cfbc"))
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
    fig = _new_figure(max(5.0 * ncol, 7.0), nrow * (4.3 * aspect + 1.0) + 0.7,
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
