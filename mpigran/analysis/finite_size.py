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


def seed_jumps(rows):
    """{seed: (nu_below, nu_above)}: for each seed, the largest sampled nu with Z <
    Z_RIGID below the smallest with Z >= Z_RIGID (nan where the seed has no sample on one
    side)."""
    out = {}
    for seed in sorted({r["seed"] for r in rows}):
        pts = sorted((r["nu"], r["Z"]) for r in rows if r["seed"] == seed
                     and np.isfinite(r["Z"]))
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
    e = {"seeds": len(jumps), "points": len(rows),
         "seed_jumps": {int(s): list(v) for s, v in jumps.items()},
         "width": float(mids.max() - mids.min()) if mids.size >= 2 else float("nan"),
         "seed_jump_mean": float(mids.mean()) if mids.size else float("nan"),
         "seed_jump_sem": (float(mids.std(ddof=1) / math.sqrt(mids.size))
                           if mids.size >= 2 else float("nan"))}
    fe = fit_entry or {}
    jp = fe.get("jump")
    if jp is None:
        try:
            nu = np.array([r["nu"] for r in rows], float)
            Z = np.array([r["Z"] for r in rows], float)
            jp = fit_jump(nu, Z)
        except ValueError:
            jp = None
    if jp is not None:
        e["jump"] = {"nu_c": float(jp.nu_c), "bracket": [float(b) for b in jp.bracket],
                     "Z_c": float(jp.Z_c), "alpha": float(jp.alpha),
                     "nu_c_boot": float((jp.boot or {}).get("nu_c", float("nan")))}
    pw = fe.get("power")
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
        s = np.where(np.isfinite(s) & (s > 0), s, np.nanmax(s[np.isfinite(s)])
                     if np.isfinite(s).any() else 1e-3)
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
            p, cov = scipy.optimize.curve_fit(_model, L, y, p0=p0, sigma=s,
                                              absolute_sigma=s is not None,
                                              bounds=([0.0, -10.0, 0.1], [1.0, 10.0, 5.0]))
            out.update(nu_inf=float(p[0]), nu_inf_err=float(math.sqrt(max(cov[0, 0], 0.0))),
                       c=float(p[1]), **{"lambda": float(1.0 / p[2])})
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


def finite_size(rows, fits):
    """{mu: {"sizes": {L: size_entry}, "extrapolation": {form: extrapolate(...)}}} from
    the static rows (``static_table``) and their fits (``static_fits``)."""
    out = {}
    for mu in sorted({r["mu"] for r in rows}):
        sel = [r for r in rows if r["mu"] == mu]
        sizes = {}
        for L in sorted({side(r) for r in sel}):
            here = [r for r in sel if side(r) == L]
            label = here[0]["size"]
            sizes[L] = size_entry(here, fits.get((mu, label)))
        ext = {}
        Ls = sorted(sizes)
        for form, key in (("jump", "nu_c"), ("power", "nu_c"), ("seeds", None)):
            if form == "seeds":
                y = [sizes[L]["seed_jump_mean"] for L in Ls]
                e = [sizes[L]["seed_jump_sem"] for L in Ls]
            else:
                y = [sizes[L].get(form, {}).get(key, float("nan")) for L in Ls]
                e = [sizes[L].get(form, {}).get("nu_c_boot", float("nan")) for L in Ls]
            ext[form] = extrapolate(Ls, y, e)
        out[mu] = {"sizes": sizes, "extrapolation": ext}
    return out
