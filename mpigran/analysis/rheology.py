"""Dimensionless numbers of a shear run and the critical-state density (SPEC §8).

- inertial number I = γ̇ d̄ sqrt(ρ_g / N), γ̇ = v / h, ρ_g = Σm / ΣπR² (the grains' own
  mass per unit grain area), N the applied (CFBC) or measured mean (CVBC) normal stress;
- stiffness number κ = k_n / N (the rigid limit is κ → ∞);
- ν_cs from ν = ν_cs − a I^b on the rigid, dense-flow branch (κ >= kappa_min,
  I <= I_max), with b = 1 (da Cruz et al., PRE 72, 021309, 2005) or b free, and errors
  from a bootstrap over seeds: the scatter of a point belongs to its seed's radii, so a
  resample draws whole seeds (every run of a seed together).
"""
from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np
import scipy.optimize

KAPPA_MIN = 1e3
I_MAX = 0.1


def inertial_number(v, h, N, mass_sum, area_sum, d=1.0):
    """I = (v / h) d sqrt((mass_sum / area_sum) / N); NaN where N <= 0 (no confining
    stress, I undefined). Works elementwise on arrays."""
    N = np.asarray(N, float)
    rho = np.asarray(mass_sum, float) / np.asarray(area_sum, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.asarray(v, float) / np.asarray(h, float) * d * np.sqrt(
            rho / np.where(N > 0, N, np.nan))
    return float(out) if out.ndim == 0 else out


def stiffness_number(kn, N):
    """κ = k_n / N; NaN where N <= 0."""
    N = np.asarray(N, float)
    with np.errstate(divide="ignore", invalid="ignore"):
        out = np.asarray(kn, float) / np.where(N > 0, N, np.nan)
    return float(out) if out.ndim == 0 else out


@dataclass
class InertialFit:
    """ν = ν_cs − a I^b fitted on κ >= kappa_min and I <= I_max."""

    nu_cs: float
    a: float
    b: float
    nu_cs_err: float = float("nan")
    a_err: float = float("nan")
    b_err: float = float("nan")
    b_fixed: bool = True
    n: int = 0
    seeds: int = 0
    kappa_min: float = KAPPA_MIN
    I_max: float = I_MAX
    errors: str = ""                  # "bootstrap over N seeds" or "fit covariance"
    boot: dict = field(default_factory=dict)

    def __call__(self, I):
        return self.nu_cs - self.a * np.asarray(I, float) ** self.b

    def as_dict(self):
        return {"nu_cs": self.nu_cs, "nu_cs_err": _num(self.nu_cs_err), "a": self.a,
                "a_err": _num(self.a_err), "b": self.b, "b_err": _num(self.b_err),
                "b_fixed": self.b_fixed, "n_runs": self.n, "n_seeds": self.seeds,
                "kappa_min": self.kappa_min, "I_max": self.I_max, "errors": self.errors}


def _num(x):
    return None if x is None or not np.isfinite(x) else float(x)


def _distinct_I(I, dex=0.05):
    """Inertial numbers that differ by more than ``dex`` decades."""
    return int(np.unique(np.round(np.log10(I) / dex)).size)


def _fit_once(I, nu, b):
    """(nu_cs, a, b, cov) by least squares; b None: free (bounded to [0.05, 3])."""
    if b is not None:
        A = np.c_[np.ones_like(I), -I ** b]
        p, res, rank, _ = np.linalg.lstsq(A, nu, rcond=None)
        if rank < 2:
            raise ValueError("fit_inertial: the I values do not separate nu_cs from a")
        dof = max(I.size - 2, 1)
        s2 = float(((nu - A @ p) ** 2).sum()) / dof
        cov = np.linalg.pinv(A.T @ A) * s2
        return float(p[0]), float(p[1]), float(b), np.sqrt(np.abs(np.diag(cov))).tolist() \
            + [float("nan")]
    if I.size < 4:
        raise ValueError(f"fit_inertial: b free needs >= 4 runs, got {I.size}")
    p1 = _fit_once(I, nu, 1.0)

    def model(x, nu_cs, a, bb):
        return nu_cs - a * x ** bb

    p, cov = scipy.optimize.curve_fit(model, I, nu, p0=[p1[0], max(p1[1], 1e-6), 1.0],
                                      bounds=([0, -np.inf, 0.05], [1.5, np.inf, 3.0]),
                                      maxfev=20000)
    err = np.sqrt(np.abs(np.diag(cov))) if np.all(np.isfinite(cov)) else \
        np.full(3, np.nan)
    return float(p[0]), float(p[1]), float(p[2]), err.tolist()


def fit_inertial(I, nu, seeds=None, kappa=None, b=1.0, kappa_min=KAPPA_MIN, I_max=I_MAX,
                 n_boot=200, rng_seed=0):
    """Fit ν = ν_cs − a I^b to runs with κ >= kappa_min and I <= I_max (b = None: b
    free). ``seeds``: each run's seed; with >= 2 seeds the errors are the standard
    deviations over a bootstrap that resamples seeds, otherwise the fit covariance's.
    Raises ValueError when fewer than 2 (b fixed) or 4 (b free) runs pass the cuts."""
    I = np.asarray(I, float)
    nu = np.asarray(nu, float)
    seeds = np.zeros(I.size, int) if seeds is None else np.asarray(seeds)
    kappa = np.full(I.size, np.inf) if kappa is None else np.asarray(kappa, float)
    sel = np.isfinite(I) & np.isfinite(nu) & (I > 0) & (I <= I_max) & (kappa >= kappa_min)
    I, nu, seeds = I[sel], nu[sel], seeds[sel]
    need = 2 if b is not None else 4
    if I.size < need:
        raise ValueError(f"fit_inertial: {I.size} run(s) with kappa >= {kappa_min:g} and "
                         f"I <= {I_max:g}")
    # seeds of one (v, N) differ in I by their h and radii only (~1%): count the distinct
    # inertial numbers, not the runs, or a fit through one point's seeds extrapolates
    if _distinct_I(I) < need:
        raise ValueError(f"fit_inertial: the runs within the cuts sample {_distinct_I(I)} "
                         f"distinct I (need {need}{' for b free' if b is None else ''})")
    nu_cs, a, bb, err = _fit_once(I, nu, b)
    fit = InertialFit(nu_cs, a, bb, *err, b_fixed=b is not None, n=int(I.size),
                      seeds=int(np.unique(seeds).size), kappa_min=kappa_min, I_max=I_max,
                      errors="fit covariance")
    useeds = np.unique(seeds)
    if useeds.size >= 2 and n_boot:
        rng = np.random.default_rng(rng_seed)
        groups = [np.flatnonzero(seeds == s) for s in useeds]
        samples = []
        for _ in range(int(n_boot)):
            idx = np.concatenate([groups[k] for k in rng.integers(0, useeds.size,
                                                                  useeds.size)])
            if _distinct_I(I[idx]) < need:
                continue
            try:
                samples.append(_fit_once(I[idx], nu[idx], b)[:3])
            except (ValueError, RuntimeError, np.linalg.LinAlgError):
                continue
        if len(samples) >= 10:
            s = np.array(samples)
            fit.nu_cs_err, fit.a_err = float(s[:, 0].std()), float(s[:, 1].std())
            fit.b_err = float(s[:, 2].std()) if b is None else float("nan")
            fit.errors = f"bootstrap over {useeds.size} seeds ({len(samples)} resamples)"
            fit.boot = {"n": len(samples)}
    return fit


def steady_mass_area(scene, radius):
    """(Σm, ΣπR²) of a run's grains from its scene's mass rule and the radii."""
    g = scene.get("grains", {})
    r = np.asarray(radius, float)
    mass = float(g.get("mass", 1.0))
    if g.get("mass_model", "uniform") == "area":
        m = mass * r ** 2 / np.mean(r ** 2)     # as mpigran.state.grain_masses
    else:
        m = np.full(r.size, mass)
    return float(m.sum()), float(math.pi * (r * r).sum())
