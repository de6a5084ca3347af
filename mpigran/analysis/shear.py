"""Fig. 1 (CVBC force chains), Fig. 3 (CVBC series and spectra), Fig. 4 (CFBC steady
<nu>, <Z> against N, and the CFBC force chains)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .loading import PAPER, _shear_rows, _steady
from .plotting import (_contact_runs, _draw_packing, _ledger_hint, _mu_color, _new_figure,
                       _palette, _save, _wall_positions, group_colors, nu_key, nu_text)
from .spectra import eta_by_point
from .tables import cfbc_points


def fig_force_chains(runs, out_dir, notes):
    """Fig. 1 from the CVBC run with contacts closest to the paper's nu = 0.80."""
    cands = [(abs(r.series["nu"][frames[0][1]] - 0.80), r, frames)
             for r, frames in _contact_runs(runs, "shear_cvbc") if len(frames) >= 2]
    if not cands:
        notes.append("Fig. 1 skipped: no CVBC run with at least two shear-stage snapshots "
                     "saved with contacts (`[output] contacts = true`, `snapshot_every`)."
                     + _ledger_hint(runs, "shear_cvbc"))
        return None, None
    cands.sort(key=lambda c: c[0])
    _, info, frames = cands[0]
    s = info.series
    zs = np.array([s["Z"][k] for _, k in frames])
    jam, loose = frames[int(np.argmax(zs))], frames[int(np.argmin(zs))]
    snaps = [info.run.snapshot(jam[0]), info.run.snapshot(loose[0])]
    fns = np.concatenate([sn["fn"][sn["fn"] > 0] for sn in snaps])
    fn_ref = float(np.max(fns)) if fns.size else 1.0
    fig = _new_figure(12, 6.2)
    axes = fig.subplots(1, 2)
    counts = []
    labels = ("t1: jammed", "t2: loose")
    for ax, (step, k), snap, lab in zip(axes, (jam, loose), snaps, labels):
        walls = _wall_positions(info, k, "shear_cvbc")
        if walls is None:
            notes.append("Fig. 1 skipped: the run has no /walls.")
            return None, None
        # (+ 0.0: a stress of -0.0 reads as 0)
        title = (f"({lab}) step {step}, strain {s['strain'][k]:.3f}: Z = {s['Z'][k]:.2f}, "
                 f"sigma = {s['sigma'][k] + 0.0:.2e}, N = {s['N'][k] + 0.0:.2e}")
        counts.append(_draw_packing(ax, snap, walls, fn_ref, title))
    v = info.result("shear_cvbc")[1].get("velocity", float("nan"))
    fig.suptitle(f"Force chains, CVBC {info.size_label}, mu = {info.mu:g}, "
                 f"nu = {s['nu'][jam[1]]:.3f}, v = {v:g} "
                 f"(line width ∝ fn, max fn = {fn_ref:.2e})", fontsize=10)
    fig.tight_layout()
    path = _save(fig, Path(out_dir) / "fig1_force_chains.png")
    meta = {"run": info.path, "jammed": (jam[0], float(s["Z"][jam[1]]), counts[0]),
            "loose": (loose[0], float(s["Z"][loose[1]]), counts[1]),
            "n_snapshots": len(frames), "fn_max": fn_ref}
    return path, meta


def fig_cvbc(runs, table, spectra, out_dir, notes):
    if not table:
        notes.append("Fig. 3 skipped: no CVBC shear runs.")
        return None
    by_run = {r.path: r for r in runs}
    # a results-ledger point keeps no series: nothing of it to draw here
    table = [t for t in table if by_run[t["path"]].series]
    if not table:
        notes.append("Fig. 3 skipped: the CVBC runs are results-ledger points, which keep "
                     "no series (report their run directories for Fig. 3).")
        return None
    nus = sorted({nu_key(row["nu_mean"]) for row in table})
    velocities = sorted({row["velocity"] for row in table})
    several_v = any(len({row["velocity"] for row in table if nu_key(row["nu_mean"]) == n})
                    > 1 for n in nus)
    nrow = len(nus) + (1 if several_v else 0)
    fig = _new_figure(15.5, 2.7 * nrow + 0.7, layout="constrained")
    axes = np.atleast_2d(fig.subplots(nrow, 3, squeeze=False))
    cmap = _palette(velocities)
    eta = {(g["nu"], g["velocity"]): g for g in eta_by_point(table, spectra)}
    for i, n in enumerate(nus):
        aZ, aS, aP = axes[i]
        shaded = False
        # sigma in units of a power of ten named in the label: matplotlib's offset text
        # would sit on the panel's title
        sig = [np.nanmax(np.abs(by_run[t["path"]].series["sigma"][
            _shear_rows(by_run[t["path"]], "shear_cvbc")[0]]), initial=0.0)
            for t in table if nu_key(t["nu_mean"]) == n]
        top = max(sig, default=0.0)
        scale = 10.0 ** np.floor(np.log10(top)) if top > 0 and np.isfinite(top) else 1.0
        for v in sorted({t["velocity"] for t in table if nu_key(t["nu_mean"]) == n}):
            col = cmap[v]
            group = sorted((t for t in table if nu_key(t["nu_mean"]) == n and
                            t["velocity"] == v), key=lambda t: t["seed"])
            psds = []
            for k, row in enumerate(group):
                r = by_run[row["path"]]
                mask, _, _ = _shear_rows(r, "shear_cvbc")
                s = r.series
                # the first seed drawn plainly, the others faint behind it
                kw = dict(lw=0.6, color=col, alpha=0.9 if k == 0 else 0.3,
                          zorder=3 if k == 0 else 2)
                aZ.plot(s["strain"][mask], s["Z"][mask], **kw)
                aS.plot(s["strain"][mask], s["sigma"][mask] / scale, **kw)
                st = s["strain"][_steady(mask)]
                if st.size and not shaded:
                    for ax in (aZ, aS):
                        ax.axvspan(st[0], st[-1], color="0.92", zorder=0)
                    shaded = True
                sp = spectra.get(row["path"])
                if sp is not None:
                    aP.loglog(sp.f, sp.psd, lw=0.5, color=col, alpha=0.3)
                    psds.append(sp)
            g = eta.get((n, v))
            if not psds:
                aP.text(0.5, 0.5, "no spectrum: steady part too short or sigma constant",
                        transform=aP.transAxes, ha="center", va="center", fontsize=8,
                        color="0.3")
                continue
            # the seeds' mean log-spectrum, when they share a frequency grid
            same = all(p.f.shape == psds[0].f.shape and np.allclose(p.f, psds[0].f)
                       for p in psds)
            f0 = psds[0].f
            mean = (10 ** np.mean([np.log10(np.maximum(p.psd, 1e-300)) for p in psds],
                                  axis=0) if same else psds[0].psd)
            aP.loglog(f0, mean, lw=1.1, color=col, alpha=0.95)
            e_mean = g["eta_mean"] if g else psds[0].eta
            fb = np.geomspace(*psds[0].band, 20)
            inband = (f0 >= fb[0]) & (f0 <= fb[-1]) & (mean > 0)
            if inband.any():
                fm = np.exp(np.mean(np.log(f0[inband])))
                pm = 10 ** np.mean(np.log10(mean[inband]))
                err = (f" ± {g['eta_sem']:.2f}" if g and np.isfinite(g["eta_sem"]) else
                       f" ± {psds[0].eta_err:.2f}" if len(psds) == 1 else "")
                aP.loglog(fb, pm * (fb / fm) ** e_mean, "--", color="tab:red"
                          if col == "k" else col, lw=1.4,
                          label=f"v = {v:g}: eta = {e_mean:.2f}{err}"
                                f" ({len(psds)} seed{'s' if len(psds) > 1 else ''})")
        aZ.set_ylabel("Z")
        aS.set_ylabel("sigma (top wall)" + (f" / {scale:.0e}" if scale != 1.0 else ""))
        aP.set_ylabel("P_sigma(f)")
        aZ.set_title(f"nu = {nu_text(n)}: coordination number", fontsize=9)
        aS.set_title(f"nu = {nu_text(n)}: shear stress", fontsize=9)
        aP.set_title(f"nu = {nu_text(n)}: spectrum of sigma (steady part)", fontsize=9)
        for ax in (aZ, aS):
            ax.set_xlabel("strain")
            ax.grid(alpha=0.3)
        aP.set_xlabel("frequency f (1/t0)")
        aP.grid(alpha=0.3)
        if aP.get_legend_handles_labels()[0]:
            aP.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0),
                      borderaxespad=0, frameon=False)
    if several_v:
        zero = []
        for ax, key, name in ((axes[-1][0], "sigma", "<sigma>"), (axes[-1][1], "N", "<N>")):
            for n in nus:
                sel = [t for t in table if nu_key(t["nu_mean"]) == n]
                vs = np.array(sorted({t["velocity"] for t in sel}))
                if vs.size < 2:
                    continue
                # the mean over seeds at each v (error: the seeds' standard error, or
                # the run's own with one seed); the seeds themselves faint
                m = np.array([np.mean([t[f"{key}_mean"] for t in sel if t["velocity"] == v])
                              for v in vs])
                e = np.array([np.std([t[f"{key}_mean"] for t in sel if t["velocity"] == v],
                                     ddof=1) / np.sqrt(sum(t["velocity"] == v for t in sel))
                              if sum(t["velocity"] == v for t in sel) > 1 else
                              next(t[f"{key}_sem"] for t in sel if t["velocity"] == v)
                              for v in vs])
                pos = m > 0
                if not pos.all():
                    zero.append(f"{name} at nu = {nu_text(n)}, v = "
                                + ", ".join(f"{x:g}" for x in vs[~pos]))
                if pos.sum() >= 1:
                    line = ax.errorbar(vs[pos], m[pos], yerr=e[pos], fmt="o-", ms=4,
                                       capsize=2, label=f"nu = {nu_text(n)}")
                    col = line[0].get_color()
                    each = [(t["velocity"], t[f"{key}_mean"]) for t in sel
                            if t[f"{key}_mean"] > 0]
                    if each:
                        ax.plot(*zip(*each), "o", color=col, ms=3, alpha=0.3)
                    if pos.sum() >= 2:   # a v^2 guide through the slowest point
                        vv = np.geomspace(vs[pos][0], vs[pos][-1], 10)
                        ax.plot(vv, m[pos][0] * (vv / vv[0]) ** 2, ":", color=col, lw=0.9)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("shear velocity v")
            ax.set_ylabel(name)
            ax.set_title(f"{name} against v (dotted: ∝ v^2 from the slowest v)", fontsize=9)
            ax.grid(alpha=0.3)
        # one legend for both panels, in the free third column
        leg = axes[-1][2]
        leg.axis("off")
        h, lab = axes[-1][0].get_legend_handles_labels()
        if h:
            leg.legend(h, lab, fontsize=8, loc="center left", frameon=False,
                       title="mean over seeds (faint: each seed)", title_fontsize=8)
        if zero:
            notes.append("Fig. 3: zero mean stress (not on the log axes): " +
                         "; ".join(zero))
    else:
        notes.append("Fig. 3: one shear velocity per solid fraction, so no mean-stress "
                     "against velocity panel.")
    fig.suptitle("CVBC shear (h fixed, top wall at velocity v), colour: v. Series: the "
                 "first seed plain, the others faint; shaded: the steady part (second "
                 "half) used for means and spectra.\nSpectra: seeds faint, their mean "
                 "log-spectrum bold, dashed: the seeds' mean slope eta over the fit band",
                 fontsize=10)
    return _save(fig, Path(out_dir) / "fig3_cvbc.png")


def fig_cfbc(table, fits, out_dir, notes):
    """Fig. 4: the steady <nu> and <Z> against the applied N, one line per (mu, v) (the
    mean over seeds, each run faint; colour: v along one colour map per mu, marker: mu),
    the paper's points and nu_c, the static fit's nu_c; one legend under both panels.
    Layers decompacted far below the critical range are marked on the bottom edge with
    their values, so the range stays readable."""
    if not table:
        notes.append("Fig. 4 skipped: no CFBC shear runs.")
        return None
    fig = _new_figure(12, 6.6, layout="constrained")
    axn, axz = fig.subplots(1, 2)
    groups = sorted({(round(t["mu"], 6), t["velocity"]) for t in table})
    colors = group_colors(groups)
    markers = {0.5: "o", 0.0: "s"}
    v_min = min(t["velocity"] for t in table)
    handles = []
    for mu, v in groups:
        sel = sorted((t for t in table if (round(t["mu"], 6), t["velocity"]) == (mu, v)),
                     key=lambda t: t["N_applied"])
        col = colors[(mu, v)]
        mk = markers.get(mu, "^")
        pts = cfbc_points(sel)
        n_runs = max(p["runs"] for p in pts)
        kw = dict(fmt=mk + ("-" if mu else "--"), color=col, ms=5, capsize=3,
                  lw=1.8 if v == v_min else 1.0,
                  label=f"mu = {mu:g}, v = {v:g}" +
                        (f" (mean of up to {n_runs} runs)" if n_runs > 1 else ""))
        N = np.array([p["N"] for p in pts])
        bad = np.array([not p["steady"] for p in pts])
        for ax, key in ((axn, "nu"), (axz, "Z")):
            y = np.array([p[key + "_mean"] for p in pts])
            h = ax.errorbar(N, y, yerr=[p[key + "_std"] for p in pts], **kw)
            if ax is axn:
                handles.append(h)
            if n_runs > 1:     # the single runs, faint
                ax.plot([t["N_applied"] for t in sel], [t[key + "_mean"] for t in sel],
                        mk, color=col, ms=3, alpha=0.35, zorder=1)
            if bad.any():      # most runs not steady in the averaging window: white dot
                ax.plot(N[bad], y[bad], mk, color="w", ms=2.5, zorder=5)
    # keep the critical range readable: far-decompacted layers (their mean over seeds)
    # go to the bottom edge, their values noted once per N
    pts_all = [(p["N"], p["nu_mean"]) for mu, v in groups for p in cfbc_points(
        [t for t in table if (round(t["mu"], 6), t["velocity"]) == (mu, v)])]
    nu_all = np.array([q[1] for q in pts_all])
    lo = min(0.76, float(np.nanmin(nu_all[nu_all > 0.7])) - 0.01) if (nu_all > 0.7).any() \
        else None
    if lo is not None and (nu_all < lo).any():
        axn.set_ylim(lo, max(0.87, float(np.nanmax(nu_all)) + 0.01))
        below = {}
        for n, nu in pts_all:
            if nu < lo:
                below.setdefault(n, []).append(nu)
        for n in below:
            axn.plot([n], [lo], "v", color="0.3", ms=6, clip_on=False, zorder=6)
        # one note in the empty dense-N corner, not beside the marks (the lines of the
        # other v pass there)
        axn.text(0.98, 0.03, "below the axis (▼), mean <nu>:\n" + "\n".join(
            f"N = {n:g}: " + ", ".join(f"{x:.2f}" for x in sorted(vals))
            for n, vals in sorted(below.items())), transform=axn.transAxes, ha="right",
            va="bottom", fontsize=7, color="0.3")
    for mu in sorted({round(t["mu"], 6) for t in table}):
        ref = PAPER["cfbc_nu_c"].get(mu)
        if ref is not None:
            handles.append(axn.axhline(ref, color=_mu_color(mu), ls=":", lw=0.9,
                                       label=f"paper nu_c(mu={mu:g}) = {ref}"))
        for key in ((mu, "all"), (mu, "24x24"), (mu, "12x12")):
            if key in fits and "power" in fits[key]:
                handles.append(axn.axhline(
                    fits[key]["power"].nu_c, color=_mu_color(mu), ls="-.", lw=0.8,
                    label=f"static fit nu_c(mu={mu:g}, {key[1]}) = "
                          f"{fits[key]['power'].nu_c:.3f}"))
                break
    pn = [p for p in PAPER["cfbc"]]
    handles.append(axn.errorbar([p[2] for p in pn], [p[3] for p in pn],
                                yerr=[p[4] for p in pn], fmt="*", color="0.3", ms=9,
                                mfc="none", capsize=3, label="paper (mu=0.5, v=1e-4)"))
    axz.errorbar([p[2] for p in pn], [p[5] for p in pn], yerr=[p[6] for p in pn], fmt="*",
                 color="0.3", ms=9, mfc="none", capsize=3)
    for ax, lab, t in ((axn, "steady <nu> (± std)", "(a) steady solid fraction"),
                       (axz, "steady <Z> (± std)", "(b) coordination number")):
        ax.set_xscale("log")
        ax.set_xlabel("applied normal stress N")
        ax.set_ylabel(lab)
        ax.set_title(t, fontsize=10)
        ax.grid(alpha=0.3)
    fig.legend(handles=handles, loc="outside lower center", ncol=3, fontsize=7.5,
               frameon=False)
    fig.suptitle("CFBC shear: the layer's own solid fraction (second half of the stage; "
                 "bold: the slowest v; white dot: most runs still drifting in that window)",
                 fontsize=10)
    return _save(fig, Path(out_dir) / "fig4_cfbc.png")


def fig_cfbc_chains(runs, out_dir, notes, targets=(1e-6, 1e-3)):
    """Fig. 4 (c): force chains of the steady CFBC layer at the lowest velocity and the
    applied stresses ``targets`` (mu = 0.5 preferred), one panel each, titled with the
    run's steady <nu> and <Z>. The snapshot drawn is the steady one whose Z is nearest
    the run's <Z>; line widths are scaled to each panel's largest force (the forces
    differ by the ratio of the applied stresses)."""
    cands = []
    for r, frames in _contact_runs(runs, "shear_cfbc"):
        _, idx, res = _shear_rows(r, "shear_cfbc")
        if not frames and "fn" in (r.run.final or {}) and r.series["stage"][-1] == idx:
            frames = [(None, r.series["step"].size - 1)]   # a short run: its final state
        n_app = float(r.stage(idx).get("normal_stress", np.nan))
        if frames and res and np.isfinite(n_app) and n_app > 0:
            cands.append((r, frames, res, n_app))
    if not cands:
        notes.append("Fig. 4 force chains skipped: no CFBC run with shear-stage snapshots "
                     "saved with contacts (`[output] contacts = true`, `snapshot_every`)."
                     + _ledger_hint(runs, "shear_cfbc"))
        return None, []
    mus = {round(c[0].mu, 6) for c in cands}
    mu = 0.5 if 0.5 in mus else sorted(mus)[-1]
    cands = [c for c in cands if round(c[0].mu, 6) == mu]
    v_min = min(float(c[2].get("velocity", np.inf)) for c in cands)
    cands = [c for c in cands if float(c[2].get("velocity", np.inf)) == v_min]
    chosen = []
    for n_t in targets:
        best = min(cands, key=lambda c: abs(np.log10(c[3] / n_t)))
        if abs(np.log10(best[3] / n_t)) <= 0.5 and best not in chosen:
            chosen.append(best)
    if not chosen:
        notes.append("Fig. 4 force chains skipped: no CFBC run with snapshots near N = " +
                     ", ".join(f"{t:g}" for t in targets) + ".")
        return None, []
    fig = _new_figure(max(6.0 * len(chosen), 7.0), 6.8, layout="constrained")
    axes = np.atleast_1d(fig.subplots(1, len(chosen)))
    meta = []
    for ax, (info, frames, res, n_app) in zip(axes, chosen):
        s = info.series
        z_mean = float(res.get("Z_mean", np.nan))
        step, k = min(frames, key=lambda f: abs(s["Z"][f[1]] - z_mean))
        snap = info.run.final if step is None else info.run.snapshot(step)
        step = int(s["step"][k]) if step is None else step
        fn = snap["fn"][snap["fn"] > 0]
        fn_ref = float(fn.max()) if fn.size else 1.0
        walls = _wall_positions(info, k, "shear_cfbc")
        if walls is None:
            notes.append("Fig. 4 force chains skipped: the run has no /walls.")
            return None, []
        nu_mean = float(res.get("nu_mean", np.nan))
        title = (f"N = {n_app:g}: <nu> = {nu_mean:.3f}, <Z> = {z_mean:.2f}\n"
                 f"drawn: strain {s['strain'][k]:.2f}, nu = {s['nu'][k]:.3f}, "
                 f"Z = {s['Z'][k]:.2f}, max fn = {fn_ref:.1e}")
        n_loaded = _draw_packing(ax, snap, walls, fn_ref, title)
        meta.append({"run": info.path, "N": n_app, "nu_mean": nu_mean, "Z_mean": z_mean,
                     "step": int(step), "Z": float(s["Z"][k]), "contacts": n_loaded})
    fig.suptitle(f"Force chains in the steady CFBC layer, {chosen[0][0].size_label}, "
                 f"mu = {mu:g}, v = {v_min:g}\n(line width ∝ fn / panel's max fn)",
                 fontsize=10)
    return _save(fig, Path(out_dir) / "fig4_cfbc_chains.png"), meta
