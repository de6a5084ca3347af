"""Finite-size analysis of the static transition (issue 17): nu_c(L) for each mu at every
box size L (grains per side), the width of the transition against L, and the
extrapolation nu_c(L) = nu_c(inf) - c L^(-1/lambda).

Per size the jump position is read three ways: the jump form's bracket (the largest
sampled nu below the jump and the smallest at or above it, all seeds pooled), the fits
of both forms (``static_fits``), and the jump of each seed alone, whose spread over
seeds is the transition's width at that size (a sharp transition in a large box has
every seed jump at the same nu).
"""
from __future__ import annotations

import math

import numpy as np
import scipy.optimize

from .fits import fit_jump

# Z below this is "no rigid network" and above it "jammed" when a seed's jump is read
# without a fit (Z jumps from ~0 to ~3.4 within 0.01 of nu_c: SPEC §7)
Z_RIGID = 1.0


def side(row):
    """Grains per side of a static row (its count is n_side^2)."""
    return int(round(math.sqrt(row["count"])))


# the coordination measures a jump is read from, first found first (``_z``)
Z_JUMP = ("Z_rigid", "Z_step", "Z")


def _z(r):
    """The coordination a jump is read from: that of the rigid network after the step
    strain's relaxation where the point has one (Z_rigid: a relaxation ended by the KE
    test can leave contacts of vanishing overlap in a loose packing, which the step's
    small kick opens, or leaves at a stress of ~0 that no rigid packing has), else Z
    after the step, else at the end of relax."""
    for k in Z_JUMP:
        z = r.get(k, float("nan"))
        if np.isfinite(z):
            return z
    return float("nan")


def seed_jumps(rows):
    """{seed: (nu_below, nu_above)}: for each seed, the largest sampled nu with Z <
    Z_RIGID below the smallest with Z >= Z_RIGID (nan where the seed has no sample on one
    side); Z after the step strain where there is one (``_z``)."""
    out = {}
    for seed in sorted({r["seed"] for r in rows}):
        pts = sorted((r["nu"], _z(r)) for r in rows if r["seed"] == seed
                     and np.isfinite(_z(r)))
        rigid = [nu for nu, z in pts if z >= Z_RIGID]
        above = min(rigid) if rigid else float("nan")
        loose = [nu for nu, z in pts if z < Z_RIGID and (not rigid or nu < above)]
        out[seed] = (max(loose) if loose else float("nan"), above)
    return out


def size_entry(rows, fit_entry=None):
    """The finite-size numbers of one (mu, L): bracket and fits of the pooled data, the
    per-seed jump positions and their spread."""
    jumps = seed_jumps(rows)
    mids = np.array([0.5 * (a + b) for a, b in jumps.values()
                     if np.isfinite(a) and np.isfinite(b)])
    widths = np.array([b - a for a, b in jumps.values() if np.isfinite(a) and np.isfinite(b)])
    e = {"seeds": len(jumps), "points": len(rows),
         "seed_jumps": {int(s): list(v) for s, v in jumps.items()},
         # a jump is known to within its bracket: the sampled grid's step, uniform
         # across it, which no number of seeds sharing the grid averages away
         "resolution": (float(widths.mean() / math.sqrt(12.0)) if widths.size
                        else float("nan")),
         "width": float(mids.max() - mids.min()) if mids.size >= 2 else float("nan"),
         "seed_jump_mean": float(mids.mean()) if mids.size else float("nan"),
         "seed_jump_sem": (float(mids.std(ddof=1) / math.sqrt(mids.size))
                           if mids.size >= 2 else float("nan"))}
    fe = fit_entry or {}
    alt = fe.get("alt", {})
    step = next((alt[k] for k in Z_JUMP[:-1] if alt.get(k)), {})
    jp = step.get("jump", fe.get("jump") if not step else None)
    if jp is None:
        try:
            nu = np.array([r["nu"] for r in rows], float)
            Z = np.array([_z(r) for r in rows], float)
            jp = fit_jump(nu, Z)
        except ValueError:
            jp = None
    if jp is not None:
        e["jump"] = {"nu_c": float(jp.nu_c), "bracket": [float(b) for b in jp.bracket],
                     "Z_c": float(jp.Z_c), "alpha": float(jp.alpha),
                     "nu_c_boot": float((jp.boot or {}).get("nu_c", float("nan")))}
    pw = step.get("power", fe.get("power") if not step else None)
    if pw is not None:
        e["power"] = {"nu_c": float(pw.nu_c), "nu_c_err": float(pw.nu_c_err),
                      "alpha": float(pw.alpha),
                      "nu_c_boot": float((pw.boot or {}).get("nu_c", float("nan")))}
    return e


def _model(L, nu_inf, c, inv_lambda):
    return nu_inf - c * np.power(L, -inv_lambda)


def extrapolate(L, nu_c, err=None, lam=None):
    """nu_c(inf) from nu_c(L) = nu_c(inf) - c L^(-1/lambda): lambda fitted when there
    are at least four sizes, else given (``lam``) or bounded by fits at lambda = 0.5 and
    2 (the spread of those goes into the uncertainty). Returns a dict with nu_inf,
    nu_inf_err, c, lambda (nan if not fitted), sizes."""
    L = np.asarray(L, float)
    y = np.asarray(nu_c, float)
    ok = np.isfinite(L) & np.isfinite(y)
    L, y = L[ok], y[ok]
    s = None
    if err is not None:
        s = np.asarray(err, float)[ok]
        good = np.isfinite(s) & (s > 0)
        # a size without its own error (one seed, or seeds that all agree) takes the
        # largest of the others', or 1e-3
        s = np.where(good, s, s[good].max() if good.any() else 1e-3)
    out = {"sizes": L.astype(int).tolist(), "nu_inf": float("nan"),
           "nu_inf_err": float("nan"), "c": float("nan"), "lambda": float("nan")}
    if L.size < 2:
        return out

    def fixed(inv):
        X = np.column_stack([np.ones_like(L), -np.power(L, -inv)])
        w = 1.0 / s if s is not None else np.ones_like(L)
        coef, *_ = np.linalg.lstsq(X * w[:, None], y * w, rcond=None)
        r = y - X @ coef
        dof = max(L.size - 2, 1)
        s2 = float((w * r) @ (w * r)) / dof if L.size > 2 else 0.0
        cov = np.linalg.pinv((X * w[:, None]).T @ (X * w[:, None])) * (s2 if s2 else 1.0)
        if s is None and L.size == 2:
            cov = cov * 0.0
        return coef, cov

    if L.size >= 4 and lam is None:
        try:
            p0 = [y.max() + 0.01, 0.1, 1.0]
            lo, hi = [0.0, -10.0, 0.1], [1.0, 10.0, 5.0]
            p, cov = scipy.optimize.curve_fit(_model, L, y, p0=p0, sigma=s,
                                              absolute_sigma=s is not None, bounds=(lo, hi))
            err = float(math.sqrt(max(cov[0, 0], 0.0)))
            # a fit that ends on a bound of 1/lambda, or whose nu_inf is not pinned
            # (data flat or not monotonic in L), says nothing of lambda: bound it instead
            on_bound = not (lo[2] * 1.01 < p[2] < hi[2] / 1.01)
            if not on_bound and np.isfinite(err) and err < 0.01:
                out.update(nu_inf=float(p[0]), nu_inf_err=err, c=float(p[1]),
                           **{"lambda": float(1.0 / p[2])})
                return out
        except (RuntimeError, ValueError):
            pass
    lams = [lam] if lam is not None else [0.5, 1.0, 2.0]
    fits = [(lm,) + fixed(1.0 / lm) for lm in lams]
    vals = np.array([f[1][0] for f in fits])
    errs = np.array([math.sqrt(max(f[2][0, 0], 0.0)) for f in fits])
    mid = fits[len(fits) // 2]
    spread = 0.5 * (vals.max() - vals.min())
    out.update(nu_inf=float(mid[1][0]), nu_inf_err=float(math.hypot(errs.max(), spread)),
               c=float(mid[1][1]), **{"lambda": float("nan")},
               lambda_range=[float(min(lams)), float(max(lams))])
    return out


def _with_resolution(err, res):
    """An error combined with the grid's resolution; either may be missing (nan)."""
    parts = [x for x in (err, res) if np.isfinite(x)]
    return float(math.hypot(*parts)) if parts else float("nan")


def finite_size(rows, fits, bands=None):
    """{mu: {"sizes": {L: size_entry}, "extrapolation": {form: extrapolate(...)}}} from
    the static rows (``static_table``) and their fits (``static_fits``); with ``bands``
    (``run_bands``) also the interior's jump (``bulk_jumps``) and its extrapolation."""
    out = {}
    bands = bands or {}
    for mu in sorted({r["mu"] for r in rows}):
        sel = [r for r in rows if r["mu"] == mu]
        sizes = {}
        for L in sorted({side(r) for r in sel}):
            here = [r for r in sel if side(r) == L]
            label = here[0]["size"]
            sizes[L] = size_entry(here, fits.get((mu, label)))
            m, e, per = bulk_jumps(here, bands)
            sizes[L].update(bulk_jump_mean=m, bulk_jump_sem=e,
                            bulk_seed_jumps={s: list(v) for s, v in per.items()})
        ext = {}
        Ls = sorted(sizes)
        # every size's error includes its grid's resolution (``size_entry``): seeds
        # that share one bracket have a sem of rounding noise, which would otherwise
        # pin the fit to that size
        res = [sizes[L]["resolution"] for L in Ls]
        for form, key in (("jump", "nu_c"), ("power", "nu_c"), ("seeds", None),
                          ("bulk", None)):
            if form in ("seeds", "bulk"):
                pre = "seed_jump" if form == "seeds" else "bulk_jump"
                y = [sizes[L][f"{pre}_mean"] for L in Ls]
                e = [sizes[L][f"{pre}_sem"] for L in Ls]
            else:
                y = [sizes[L].get(form, {}).get(key, float("nan")) for L in Ls]
                e = [sizes[L].get(form, {}).get("nu_c_boot", float("nan")) for L in Ls]
            e = [_with_resolution(x, r) for x, r in zip(e, res)]
            ext[form] = extrapolate(Ls, y, e)
        out[mu] = {"sizes": sizes, "extrapolation": ext}
    return out


def run_bands(runs):
    """{path: {"bottom", "top", "interior"}}: the solid fraction of the two wall bands
    (two grains thick) and of the interior of every static point that has them (ledger
    points; run directories with a final state)."""
    from ..ledger import band_fractions
    out = {}
    for r in runs:
        if "static" not in r.kinds:
            continue
        b = getattr(r.run, "rec", {}).get("bands") if hasattr(r.run, "rec") else None
        if b is None and r.run.final and r.run.walls and "y" in r.run.walls:
            w = r.run.walls
            wr = 0.5 * float(r.scene.get("walls", {}).get("grain_diameter", 1.0))
            side_ = np.asarray(w["side"])
            wy = np.asarray(w["y"], float)
            b = band_fractions(r.run.final["y"], r.run.final["radius"],
                               float(w["length"][0]), float(wy[side_ == 0].max()) + wr,
                               float(wy[side_ == 1].min()) - wr)
        if b:
            out[r.path] = b
    return out


def wall_bands(runs, bands=None):
    """{(mu, L): (mean of the two wall bands' nu minus the interior's, interior nu, n)}
    over the static points that carry band fractions (``run_bands``)."""
    bands = run_bands(runs) if bands is None else bands
    acc = {}
    for r in runs:
        b = bands.get(r.path)
        if not b:
            continue
        L = int(round(math.sqrt(r.count)))
        acc.setdefault((r.mu, L), []).append((0.5 * (b["bottom"] + b["top"]) - b["interior"],
                                              b["interior"]))
    return {k: (float(np.mean([d for d, _ in v])), float(np.mean([i for _, i in v])), len(v))
            for k, v in acc.items()}


def bulk_jumps(rows, bands):
    """The jump in the interior's solid fraction: for each seed, the interior nu of the
    two points that bracket its jump (``seed_jumps``), their midpoint; then the mean ±
    sem over seeds. The bands next to the walls are looser than the interior (the rough
    walls' bumps keep grains out) and make up 4 of the L rows, so the nominal nu_c
    carries a wall share that shrinks as 1/L; the interior's does not. Returns (mean,
    sem, {seed: (interior below, interior above)}) or nans."""
    jumps = seed_jumps(rows)
    by = {(r["seed"], round(r["nu"], 6)): bands.get(r.get("path"), {}).get("interior")
          for r in rows}
    per = {}
    for seed, (a, b) in jumps.items():
        if not (np.isfinite(a) and np.isfinite(b)):
            continue
        ia, ib = by.get((seed, round(a, 6))), by.get((seed, round(b, 6)))
        if ia is not None and ib is not None:
            per[int(seed)] = (float(ia), float(ib))
    mids = np.array([0.5 * (a + b) for a, b in per.values()])
    if not mids.size:
        return float("nan"), float("nan"), per
    sem = float(mids.std(ddof=1) / math.sqrt(mids.size)) if mids.size >= 2 else float("nan")
    return float(mids.mean()), sem, per


def cfbc_by_size(cfm, fs):
    """CFBC layers of several sizes at one shear rate and N (a larger layer is sheared at
    the 24x24 layer's v / h, so I matches): per (mu, N, shear rate to 10%, L) the mean
    ± sem over seeds of <nu> and I, beside the static nu_c(L) of that mu (the seeds'
    jumps, nominal and interior). Only groups that hold two sizes or more."""
    groups = {}
    for t in cfm:
        g = t.get("gamma_dot", float("nan"))
        if not (np.isfinite(g) and g > 0 and np.isfinite(t.get("nu_mean", np.nan))):
            continue
        key = (t["mu"], float(t["N_applied"]), round(math.log10(g) * 20))
        groups.setdefault(key, []).append(t)
    out = []
    for (mu, N, _), ts in sorted(groups.items()):
        sizes = sorted({int(round(math.sqrt(t["count"]))) for t in ts})
        if len(sizes) < 2:
            continue
        st = fs.get(mu, {}).get("sizes", {})
        for L in sizes:
            here = [t for t in ts if int(round(math.sqrt(t["count"]))) == L]
            nu = np.array([t["nu_mean"] for t in here], float)
            s = st.get(L, {})
            out.append({"mu": mu, "N": N, "L": L, "runs": len(here),
                        "gamma_dot": float(np.mean([t["gamma_dot"] for t in here])),
                        "I": float(np.mean([t["I"] for t in here])),
                        "nu_mean": float(nu.mean()),
                        "nu_sem": (float(nu.std(ddof=1) / math.sqrt(nu.size))
                                   if nu.size >= 2 else float("nan")),
                        "static_nu_c": s.get("seed_jump_mean", float("nan")),
                        "static_bulk_nu_c": s.get("bulk_jump_mean", float("nan"))})
    return out


def fig_finite_size(fs, out_dir):
    """nu_c(L) against 1/L for each mu and form, with the extrapolations; None when no mu
    has two sizes."""
    from .plotting import _mu_color, _new_figure, _save
    mus = [mu for mu, e in fs.items() if len(e["sizes"]) >= 2]
    if not mus:
        return None
    fig = _new_figure(11, 4.2, layout="constrained")
    ax, aw = fig.subplots(1, 2)
    marks = {"jump": "o", "power": "s", "seeds": "^", "bulk": "D"}
    for mu in mus:
        e = fs[mu]
        Ls = np.array(sorted(e["sizes"]), float)
        col = _mu_color(mu)
        for form, m in marks.items():
            if form in ("seeds", "bulk"):
                pre = "seed_jump" if form == "seeds" else "bulk_jump"
                y = [e["sizes"][L].get(f"{pre}_mean", np.nan) for L in Ls.astype(int)]
                err = [e["sizes"][L].get(f"{pre}_sem", np.nan) for L in Ls.astype(int)]
                if not np.isfinite(y).any():
                    continue
            else:
                y = [e["sizes"][L].get(form, {}).get("nu_c", np.nan) for L in Ls.astype(int)]
                err = [e["sizes"][L].get(form, {}).get("nu_c_boot", np.nan)
                       for L in Ls.astype(int)]
            ax.errorbar(1.0 / Ls, y, yerr=np.nan_to_num(err), fmt=m, color=col,
                        mfc="none" if form != "jump" else col, capsize=2,
                        label=f"mu = {mu:g}, {form if form != 'bulk' else 'interior'}")
            ex = e["extrapolation"].get(form, {"nu_inf": np.nan})
            if np.isfinite(ex["nu_inf"]):
                x = np.linspace(0, 1.0 / Ls.min(), 50)
                lam = ex["lambda"] if np.isfinite(ex["lambda"]) else 1.0
                ax.plot(x, ex["nu_inf"] - ex["c"] * x ** (1.0 / lam), color=col, lw=0.8,
                        ls={"seeds": "-", "bulk": "--"}.get(form, ":"))
        widths = [e["sizes"][L]["width"] for L in Ls.astype(int)]
        aw.plot(Ls, widths, "o-", color=col, label=f"mu = {mu:g}")
    ax.set_xlabel("1 / L (grains per side)")
    ax.set_ylabel("nu_c(L)")
    ax.set_xlim(left=0)
    ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.01, 1.0))
    aw.set_xscale("log")
    # the sizes themselves as ticks (a log axis would label its minor ticks over them)
    sizes = sorted({int(L) for mu in mus for L in fs[mu]["sizes"]})
    aw.minorticks_off()
    aw.set_xticks(sizes, [str(L) for L in sizes])
    aw.set_xlabel("L (grains per side)")
    aw.set_ylabel("spread of the seeds' jumps")
    aw.legend(fontsize=8)
    fig.suptitle("Finite-size analysis of the static transition: lines nu_c(inf) - c L^(-1/lambda)")
    return _save(fig, out_dir / "fig8_finite_size.png")


def _f(x, nd=4):
    return "–" if x is None or not np.isfinite(x) else f"{x:.{nd}f}"


def finite_size_md(fs, bands):
    """Markdown of the finite-size analysis."""
    f = _f
    md = ["## Finite size: nu_c(L)", "",
          "Per size L (grains per side), read from the rigid network's Z after the "
          "step strain (Z_rigid: Z_step where the packing carries a confining stress of "
          "at least the step strain's drift_floor x k_n, else 0; a relaxation ended by "
          "the KE test leaves vanishing contacts in loose packings, which the step opens "
          "or leaves at a stress of ~0): the jump form's nu_c and its bracket (all seeds "
          "pooled), the paper's power law nu_c, the mean ± sem of the seeds' own jumps "
          f"(largest nu with Z < {Z_RIGID:g} to the smallest with Z >= {Z_RIGID:g}) and "
          "their spread (the transition's width at that size); the wall bands (two "
          "grains thick) against the interior, and the seeds' jumps in the interior's own "
          "solid fraction (the interior nu of the two points around each seed's jump).",
          ""]
    rows = []
    for mu, e in fs.items():
        for L, s in sorted(e["sizes"].items()):
            jp, pw = s.get("jump", {}), s.get("power", {})
            br = jp.get("bracket", [np.nan, np.nan])
            db, inner, nb = bands.get((mu, L), (np.nan, np.nan, 0))
            rows.append([f"{mu:g}", str(L), str(s["points"]), str(s["seeds"]),
                         f"{f(jp.get('nu_c'))} ({f(br[0], 4)}, {f(br[1], 4)}]",
                         f(pw.get("nu_c")),
                         f"{f(s['seed_jump_mean'])} ± {f(s['seed_jump_sem'])}",
                         f(s["width"]), f"{f(db, 3)} ({nb})" if nb else "–",
                         f(inner) if nb else "–",
                         f"{f(s.get('bulk_jump_mean'))} ± {f(s.get('bulk_jump_sem'))}"])
    md.append("| mu | L | points | seeds | jump nu_c (bracket) | power nu_c | seeds' jumps "
              "| width | wall bands - interior (n) | interior nu (all points) "
              "| seeds' jumps, interior nu |")
    md.append("|" + "---|" * 11)
    md += ["| " + " | ".join(r) + " |" for r in rows]
    md += ["", "Extrapolation nu_c(L) = nu_c(inf) - c L^(-1/lambda) (lambda fitted with "
           "four sizes or more, else the middle of fits at lambda = 0.5, 1, 2, whose spread "
           "is in the error):", ""]
    md.append("| mu | from | sizes | nu_c(inf) | c | lambda |")
    md.append("|---|---|---|---|---|---|")
    for mu, e in fs.items():
        for form, ex in e["extrapolation"].items():
            lam = f(ex["lambda"], 2) if np.isfinite(ex["lambda"]) else \
                ("bounded " + "–".join(f"{x:g}" for x in ex.get("lambda_range", [])))
            md.append(f"| {mu:g} | {form} | {', '.join(map(str, ex['sizes']))} | "
                      f"{f(ex['nu_inf'])} ± {f(ex['nu_inf_err'])} | {f(ex['c'], 3)} | {lam} |")
    return md + [""]


def cfbc_by_size_md(rows):
    """Markdown of ``cfbc_by_size``."""
    f = _f
    md = ["## CFBC against size at one inertial number", "",
          "Layers of several sizes at one shear rate (a larger layer at the 24x24 "
          "layer's v / h, so I matches) and one N: steady <nu> (mean ± sem over seeds) "
          "beside the static transition of the same size (the seeds' jumps, nominal and "
          "in the interior's solid fraction).", "",
          "| mu | N | L | runs | gamma_dot | I | <nu> | static nu_c(L) | static, interior |",
          "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        md.append(f"| {r['mu']:g} | {r['N']:g} | {r['L']} | {r['runs']} | "
                  f"{r['gamma_dot']:.3g} | {r['I']:.3g} | {f(r['nu_mean'])} ± "
                  f"{f(r['nu_sem'])} | {f(r['static_nu_c'])} | {f(r['static_bulk_nu_c'])} |")
    return md + [""]
