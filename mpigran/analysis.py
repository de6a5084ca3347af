"""Fits, spectra, figures and tables from run directories (``mpigran report``).

The only module that imports scipy and matplotlib. Figures use matplotlib's
object-oriented API on the Agg canvas (no pyplot, no global backend switch), so the
report runs headless and leaves a notebook's backend alone.

The figures follow the paper's (Aharonov & Sparks, SPEC §6):

- Fig. 1 force chains of a CVBC run at its most jammed and its loosest snapshot;
- Fig. 2 static Z, N, G against nu, with the paper's power law Z = A (nu - nu_c)^alpha and
  the jump form Z = Z_c + A (nu - nu_c)^alpha (SPEC §7), N ∝ Z (nu - nu_c), G ∝ Z;
- Fig. 3 CVBC series of Z and sigma against strain, stress spectra and their slope eta;
- Fig. 4 CFBC steady <nu> and <Z> against the applied normal stress N.

Everything a figure needs is computed by small functions (``load_runs``,
``static_table``, ``fit_power_law``, ``fit_jump``, ``bootstrap``, ``spectrum_slope``,
``shear_table``) that work without matplotlib being asked for anything.
"""
from __future__ import annotations

import math
import os
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import scipy.optimize
import scipy.signal
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.figure import Figure
from matplotlib.patches import Circle

from .io import InputError, open_run

__all__ = [
    "PAPER",
    "RunInfo",
    "load_runs",
    "static_table",
    "PowerLawFit",
    "JumpFit",
    "fit_power_law",
    "fit_jump",
    "bootstrap",
    "fit_proportional",
    "SpectrumFit",
    "spectrum_slope",
    "shear_table",
    "static_fits",
    "cvbc_spectra",
    "Z_VARIANTS",
    "fig_force_chains",
    "fig_static",
    "fig_cvbc",
    "fig_cfbc",
    "report",
]

# The paper's numbers (its text on Figures 2 and 4), for side-by-side tables.
PAPER = {
    "static": {0.0: {"nu_c": (0.83, 0.01), "alpha": (0.5, 0.1)},
               0.5: {"nu_c": (0.805, 0.01), "alpha": (0.3, 0.05)}},
    "cfbc": [  # mu, v, N, <nu>, std, <Z>, std
        (0.5, 1e-4, 1e-6, 0.806, 0.002, 1.92, 0.13),
        (0.5, 1e-4, 1e-3, 0.809, 0.003, 2.86, 0.06),
    ],
    "cfbc_nu_c": {0.5: 0.805, 0.0: 0.835},
    "cvbc_eta": {"below": 0.0, "above": -2.0},
}

SHEAR = ("shear_cvbc", "shear_cfbc")


# ============================================================================ loading

@dataclass
class RunInfo:
    """One run directory, classified by the stages it has results for."""

    path: str
    run: object                      # mpigran.io.Run
    scene: dict                      # the resolved scene (TOML parsed)
    name: str
    mu: float
    count: int
    seed: int
    kinds: set = field(default_factory=set)   # {"static", "shear_cvbc", "shear_cfbc"}

    @property
    def results(self):
        return self.run.results

    @property
    def series(self):
        return self.run.series

    @property
    def size_label(self):
        n = int(round(math.sqrt(self.count)))
        return f"{n}x{n}" if n * n == self.count else f"{self.count}"

    def result(self, stage_type, last=True):
        """(index, attrs) of the last (or first) result of a stage type, or (None, None)."""
        hits = [(int(k.partition("_")[0]), v) for k, v in self.results.items()
                if k.partition("_")[2] == stage_type and k.partition("_")[0].isdigit()]
        if not hits:
            return None, None
        return hits[-1] if last else hits[0]

    def stage(self, index):
        stages = self.scene.get("stages", [])
        return stages[index] if index is not None and 0 <= index < len(stages) else {}


def _run_files(dirs):
    """run.h5 files under each given directory (itself a run dir, or a tree of them)."""
    seen = []
    for d in dirs:
        p = Path(d)
        if p.is_file() and p.suffix == ".h5":
            cands = [p]
        elif (p / "run.h5").is_file():
            cands = [p / "run.h5"]
        elif p.is_dir():
            cands = sorted(p.rglob("run.h5"))
        else:
            raise InputError(d, "no such run directory")
        for c in cands:
            c = c.resolve()
            if c not in seen:
                seen.append(c)
    return seen


def load_runs(dirs, warn=None):
    """RunInfo of every run.h5 found in ``dirs`` (run directories or trees of them).

    Unreadable files are skipped (reported through ``warn(message)`` if given)."""
    out = []
    for f in _run_files(dirs):
        try:
            run = open_run(f)
            scene = tomllib.loads(run.scene_text) if run.scene_text else {}
        except (InputError, OSError, ValueError) as e:
            if warn:
                warn(f"skipped {f}: {e}")
            continue
        grains = scene.get("grains", {})
        count = grains.get("count") or (grains.get("n_side", 0) ** 2)
        info = RunInfo(path=str(f.parent), run=run, scene=scene,
                       name=scene.get("name", f.parent.name),
                       mu=float(scene.get("contact", {}).get("mu", float("nan"))),
                       count=int(count), seed=int(grains.get("seed", 0)))
        types = {k.partition("_")[2] for k in run.results}
        planned = {st.get("type") for st in scene.get("stages", [])}
        if "step_strain" in types or ("relax" in types and not planned & set(SHEAR)):
            info.kinds.add("static")
        state = getattr(run, "state", "finished")
        if state != "finished" and warn:
            warn(f"{info.path}: {state} (stage {len(run.results) + 1} of "
                 f"{len(planned and scene['stages'])}): only its finished stages are "
                 "reported")
        info.kinds |= types & set(SHEAR)
        if not info.kinds and warn:
            warn(f"{info.path}: no relax, step_strain or shear results (unfinished run?)")
        out.append(info)
    return out


# ============================================================================ static

Z_VARIANTS = {
    "Z": "Z at the end of relax (SPEC §7)",
    "Z_step": "Z after the step strain's relaxation",
    "Z_nr": "Z_nr (rattlers removed), end of relax",
}


def static_table(runs):
    """Per static run: mu, count, size, seed, nu, Z, Z_nr, N, G, Z_step, converged.

    Z, Z_nr and N are the relaxed state's (SPEC §7: read at the end of relax), N the mean
    of the top and bottom walls; G is the step strain's (nan when the run has none) and
    Z_step the coordination at the end of the step strain's own relaxation: in loose
    packings the relax stage can end with many contacts of vanishing overlap that the
    small kick of the step opens (see the report notes)."""
    rows = []
    for r in runs:
        if "static" not in r.kinds:
            continue
        _, rel = r.result("relax")
        _, ss = r.result("step_strain", last=False)
        src = rel or ss
        if src is None:
            continue
        n_top, n_bot = src.get("N", np.nan), src.get("N_bottom", np.nan)
        rows.append({
            "path": r.path, "mu": r.mu, "count": r.count, "size": r.size_label,
            "seed": r.seed, "nu": float(src.get("nu", np.nan)),
            "Z": float(src.get("Z", np.nan)), "Z_nr": float(src.get("Z_nr", np.nan)),
            "N": float(np.nanmean([n_top, n_bot])),
            "G": float(ss.get("G", np.nan)) if ss else np.nan,
            "Z_step": float(ss.get("Z", np.nan)) if ss else np.nan,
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


# ---------------------------------------------------------------------------- fits

class _Fit:
    params: tuple = ()

    def values(self):
        """The fitted parameters by name."""
        return {p: getattr(self, p) for p in self.params}


@dataclass
class PowerLawFit(_Fit):
    """Z = A (nu - nu_c)^alpha above nu_c, 0 below (the paper's form)."""

    nu_c: float
    A: float
    alpha: float
    nu_c_err: float = float("nan")
    A_err: float = float("nan")
    alpha_err: float = float("nan")
    rss: float = float("nan")
    n: int = 0
    cov: np.ndarray | None = None
    boot: dict | None = None          # parameter -> bootstrap std

    params = ("nu_c", "A", "alpha")

    def __call__(self, nu):
        x = np.clip(np.asarray(nu, float) - self.nu_c, 0.0, None)
        return self.A * x ** self.alpha


@dataclass
class JumpFit(_Fit):
    """Z = Z_c + A (nu - nu_c)^alpha above nu_c, 0 below (the jamming form, SPEC §7).

    The data only bracket nu_c between two sampled solid fractions: ``bracket`` gives the
    largest sampled nu below nu_c and the smallest at or above it."""

    nu_c: float
    Z_c: float
    A: float
    alpha: float
    nu_c_err: float = float("nan")
    Z_c_err: float = float("nan")
    A_err: float = float("nan")
    alpha_err: float = float("nan")
    rss: float = float("nan")
    n: int = 0
    bracket: tuple = (float("nan"), float("nan"))
    cov: np.ndarray | None = None
    boot: dict | None = None

    params = ("nu_c", "Z_c", "A", "alpha")

    def __call__(self, nu):
        nu = np.asarray(nu, float)
        x = np.clip(nu - self.nu_c, 0.0, None)
        return np.where(nu >= self.nu_c, self.Z_c + self.A * x ** self.alpha, 0.0)


_ALPHA_COARSE = np.concatenate([np.linspace(0.02, 1.0, 25), np.linspace(1.1, 3.0, 12)])


def _xpow(nu, nu_c_grid, alphas):
    """x^alpha with x = (nu - nu_c)_+ for every (nu_c, alpha): shape (n_c, n_a, n_pts)."""
    x = np.clip(nu[None, :] - nu_c_grid[:, None], 0.0, None)          # (n_c, n)
    with np.errstate(divide="ignore"):
        lx = np.where(x > 0, np.log(x), -np.inf)
    return np.exp(alphas[None, :, None] * lx[:, None, :])              # (n_c, n_a, n)


def _rss_power(nu, Z, w, grid, alphas):
    """RSS of the best A >= 0 (linear) at every (nu_c, alpha), and that A."""
    xa = _xpow(nu, grid, alphas)
    sxx = (w * xa * xa).sum(-1)
    sxz = (w * xa * Z).sum(-1)
    A = np.where(sxx > 0, sxz / np.where(sxx > 0, sxx, 1.0), 0.0).clip(0.0, None)
    # sum w (Z - A x)^2 = sum w Z^2 - 2 A sxz + A^2 sxx
    rss = (w * Z * Z).sum() - 2 * A * sxz + A * A * sxx
    return rss, (A,)


def _rss_jump(nu, Z, w, grid, alphas):
    """RSS of the best Z_c >= 0, A >= 0 (linear) at every (nu_c, alpha), points below
    nu_c counted against Z = 0."""
    xa = _xpow(nu, grid, alphas)                          # (c, a, n)
    above = (nu[None, :] >= grid[:, None])                # at nu_c itself Z = Z_c
    m = above[:, None, :] * w                             # weights of the points above
    s1, sx, sxx = m.sum(-1), (m * xa).sum(-1), (m * xa * xa).sum(-1)
    sz, sxz = (m * Z).sum(-1), (m * xa * Z).sum(-1)
    szz = (m * Z * Z).sum(-1)
    det = s1 * sxx - sx * sx
    ok = det > 1e-14 * np.maximum(s1 * sxx, 1e-300)
    zc = np.where(ok, (sxx * sz - sx * sxz) / np.where(ok, det, 1), 0.0)
    a = np.where(ok, (s1 * sxz - sx * sz) / np.where(ok, det, 1), 0.0)
    # the constraints Z_c >= 0, A >= 0: the one-parameter fits on the boundary
    bad = (zc < 0) | (a < 0) | ~ok
    a1 = np.where(sxx > 0, sxz / np.where(sxx > 0, sxx, 1), 0).clip(0, None)   # Z_c = 0
    z1 = np.where(s1 > 0, sz / np.where(s1 > 0, s1, 1), 0).clip(0, None)       # A = 0
    r_a1 = szz - 2 * a1 * sxz + a1 * a1 * sxx
    r_z1 = szz - 2 * z1 * sz + z1 * z1 * s1
    use_a1 = r_a1 <= r_z1
    zc = np.where(bad, np.where(use_a1, 0.0, z1), zc)
    a = np.where(bad, np.where(use_a1, a1, 0.0), a)
    rss = (szz - 2 * zc * sz - 2 * a * sxz + zc * zc * s1 + 2 * zc * a * sx + a * a * sxx)
    below_rss = ((~above) * w * Z * Z).sum(-1)            # (c,)
    return rss + below_rss[:, None], (zc, a)


def _grid_search(rss_fn, nu, Z, w, lo, hi):
    """Global minimum over (nu_c, alpha): a coarse grid, then a fine one around it."""
    step = 2.5e-3
    u = np.unique(nu)

    def off_data(g):
        # nu_c exactly at a sampled nu would make that point's side a rounding accident
        return g[np.abs(g[:, None] - u[None, :]).min(axis=1) > 1e-7] if g.size > 1 else g

    grid = off_data(np.arange(lo, hi, step) + 0.5 * step if hi > lo + step else
                    np.array([lo]))
    rss, lin = rss_fn(nu, Z, w, grid, _ALPHA_COARSE)
    ic, ia = np.unravel_index(np.argmin(rss), rss.shape)
    a0 = _ALPHA_COARSE[ia]
    g2 = off_data(np.arange(max(lo, grid[ic] - 2 * step),
                            min(hi, grid[ic] + 2 * step) + 1e-12, 1e-4))
    a2 = np.linspace(max(0.01, a0 - 0.1), a0 + 0.1, 41)
    rss2, lin2 = rss_fn(nu, Z, w, g2, a2)
    jc, ja = np.unravel_index(np.argmin(rss2), rss2.shape)
    if rss2[jc, ja] <= rss[ic, ia]:
        return (float(g2[jc]), float(a2[ja]), [float(x[jc, ja]) for x in lin2],
                float(rss2[jc, ja]))
    return float(grid[ic]), float(a0), [float(x[ic, ia]) for x in lin], float(rss[ic, ia])


def _weights(sigma, n):
    if sigma is None:
        return np.ones(n)
    s = np.asarray(sigma, float)
    floor = max(np.nanmax(s) * 1e-3, 1e-12) if np.isfinite(s).any() else 1.0
    return 1.0 / np.maximum(np.nan_to_num(s, nan=floor), floor) ** 2


def _clean(nu, Z, sigma=None):
    # a measured nu equals the requested one to ~1e-12: round so that seeds share a nu
    nu = np.round(np.asarray(nu, float).ravel(), 9)
    Z = np.asarray(Z, float).ravel()
    ok = np.isfinite(nu) & np.isfinite(Z)
    s = None if sigma is None else np.asarray(sigma, float).ravel()[ok]
    return nu[ok], Z[ok], s


def fit_power_law(nu, Z, sigma=None, nu_c_below=0.05, polish=True):
    """Fit the paper's Z = A (nu - nu_c)^alpha above nu_c (0 below) to all points.

    The points below nu_c (Z ≈ 0) are kept: they bound nu_c from below, which points
    above alone cannot do. The piecewise model has no useful derivative in nu_c at a data
    point, so a grid over (nu_c, alpha) with A solved linearly finds the global minimum;
    ``scipy.optimize.curve_fit`` then polishes it and gives the covariance (errors from
    it, scaled by the residual variance). ``sigma``: optional per-point errors.
    nu_c is searched in [min(nu) - nu_c_below, max(nu)).
    """
    nu, Z, sigma = _clean(nu, Z, sigma)
    if nu.size < 3 or not (Z > 0).any():
        raise ValueError(f"fit_power_law: need >= 3 points with some Z > 0, got {nu.size}")
    w = _weights(sigma, nu.size)
    nu_c, alpha, (A,), rss = _grid_search(_rss_power, nu, Z, w, nu.min() - nu_c_below,
                                          nu.max())
    best = PowerLawFit(nu_c, A, alpha, rss=rss, n=nu.size)
    if not polish:
        return best

    def model(v, nu_c, a, alpha):
        return a * np.clip(v - nu_c, 0.0, None) ** alpha

    lo = [nu.min() - nu_c_below, 0.0, 0.01]
    hi = [nu.max(), np.inf, 5.0]
    p0 = np.clip([nu_c, max(A, 1e-12), alpha], np.array(lo) + 1e-12, np.array(hi) - 1e-12)
    cov = None
    try:
        p, cov = scipy.optimize.curve_fit(
            model, nu, Z, p0=p0, sigma=None if sigma is None else 1 / np.sqrt(w),
            bounds=(lo, hi), maxfev=20000)
        r = float((w * (Z - model(nu, *p)) ** 2).sum())
        if r <= best.rss * (1 + 1e-9) + 1e-300:
            best = PowerLawFit(*map(float, p), rss=r, n=nu.size)
        else:
            cov = None
    except (RuntimeError, ValueError):
        cov = None
    if cov is None or not np.all(np.isfinite(np.diag(cov))):
        cov = _cov_at(model, nu, Z, w, best.values().values())
    best.cov = cov
    if cov is not None and np.all(np.isfinite(np.diag(cov))):
        errs = np.sqrt(np.abs(np.diag(cov)))
        best.nu_c_err, best.A_err, best.alpha_err = map(float, errs)
    return best


def _cov_at(model, nu, Z, w, p):
    """Covariance at fixed parameters from a numerical Jacobian (Gauss-Newton)."""
    p = np.asarray(list(p), float)
    J = np.empty((nu.size, p.size))
    for k in range(p.size):
        h = 1e-6 * max(abs(p[k]), 1e-3)
        dp = np.zeros_like(p)
        dp[k] = h
        J[:, k] = (model(nu, *(p + dp)) - model(nu, *(p - dp))) / (2 * h)
    dof = max(nu.size - p.size, 1)
    s2 = float((w * (Z - model(nu, *p)) ** 2).sum()) / dof
    try:
        return np.linalg.pinv((J * w[:, None]).T @ J) * s2
    except np.linalg.LinAlgError:
        return None


def fit_jump(nu, Z, sigma=None, nu_c_below=0.02, polish=True):
    """Fit Z = Z_c + A (nu - nu_c)^alpha above nu_c, 0 below (modern jamming, SPEC §7).

    Grid over (nu_c, alpha) with Z_c >= 0 and A >= 0 solved by linear least squares,
    then a fixed-nu_c ``curve_fit`` of (Z_c, A, alpha) for their covariance. The data
    only bracket nu_c between the sampled solid fractions around the jump (``bracket``);
    ``nu_c_err`` is half that bracket (combine it with ``bootstrap`` over seeds).
    """
    nu, Z, sigma = _clean(nu, Z, sigma)
    if nu.size < 4 or not (Z > 0).any():
        raise ValueError(f"fit_jump: need >= 4 points with some Z > 0, got {nu.size}")
    w = _weights(sigma, nu.size)
    nu_c, alpha, (zc, a), rss = _grid_search(_rss_jump, nu, Z, w, nu.min() - nu_c_below,
                                             nu.max())
    lower = nu[nu < nu_c]
    upper = nu[nu >= nu_c]
    bracket = (float(lower.max()) if lower.size else float("nan"),
               float(upper.min()) if upper.size else float("nan"))
    fit = JumpFit(nu_c, zc, a, alpha, rss=rss, n=nu.size, bracket=bracket)
    if np.isfinite(bracket[0]) and np.isfinite(bracket[1]):
        fit.nu_c_err = 0.5 * (bracket[1] - bracket[0])
    sel = nu >= nu_c
    if not polish or sel.sum() <= 3:
        return fit

    def model(v, z_c, aa, alpha):
        return z_c + aa * np.clip(v - nu_c, 0.0, None) ** alpha

    p0 = np.clip([fit.Z_c, fit.A, fit.alpha], [1e-12, 1e-12, 0.011], [np.inf, np.inf, 4.99])
    cov = None
    try:
        p, cov = scipy.optimize.curve_fit(
            model, nu[sel], Z[sel], p0=p0,
            sigma=None if sigma is None else 1 / np.sqrt(w[sel]),
            bounds=([0, 0, 0.01], [np.inf, np.inf, 5.0]), maxfev=20000)
        r = float((w[sel] * (Z[sel] - model(nu[sel], *p)) ** 2).sum()) + \
            float((w[~sel] * Z[~sel] ** 2).sum())
        if r <= fit.rss * (1 + 1e-9):
            fit.Z_c, fit.A, fit.alpha, fit.rss = float(p[0]), float(p[1]), float(p[2]), r
        else:
            cov = None
    except (RuntimeError, ValueError):
        cov = None
    if cov is None or not np.all(np.isfinite(np.diag(cov))):
        cov = _cov_at(model, nu[sel], Z[sel], w[sel], [fit.Z_c, fit.A, fit.alpha])
    fit.cov = cov
    if cov is not None and np.all(np.isfinite(np.diag(cov))):
        fit.Z_c_err, fit.A_err, fit.alpha_err = map(float, np.sqrt(np.abs(np.diag(cov))))
    return fit


def bootstrap(fit_fn, nu, Z, n_boot=200, seed=0, decimals=6, **fit_kw):
    """Standard deviation of each fitted parameter over bootstrap resamples.

    With several seeds at a solid fraction the seeds are resampled within each nu (a
    bootstrap over seeds: the spread comes from packing-to-packing variation); with one
    seed per nu, whole points are resampled instead. ``fit_kw`` go to ``fit_fn`` (e.g.
    ``polish=False``: the grid alone, ten times faster). Returns {param: std, "_n": number
    of successful resamples, "_mode"} (empty if fewer than 10 resamples succeeded)."""
    nu, Z, _ = _clean(nu, Z)
    rng = np.random.default_rng(seed)
    key = np.round(nu, decimals)
    groups = [np.flatnonzero(key == k) for k in np.unique(key)]
    per_nu = max(len(g) for g in groups) > 1
    samples = []
    for _ in range(int(n_boot)):
        if per_nu:
            idx = np.concatenate([rng.choice(g, g.size) for g in groups])
        else:
            idx = rng.choice(nu.size, nu.size)
        try:
            f = fit_fn(nu[idx], Z[idx], **fit_kw)
        except (ValueError, RuntimeError, np.linalg.LinAlgError):
            continue
        samples.append(list(f.values().values()))
        names = list(f.values())
    if len(samples) < 10:
        return {}
    s = np.array(samples)
    out = {n: float(np.std(s[:, k])) for k, n in enumerate(names)}
    out["_n"] = len(samples)
    out["_mode"] = "seeds within nu" if per_nu else "points"
    return out


def fit_proportional(x, y):
    """y = c x through the origin: (c, c_err, r2)."""
    x = np.asarray(x, float)
    y = np.asarray(y, float)
    ok = np.isfinite(x) & np.isfinite(y)
    x, y = x[ok], y[ok]
    sxx = float((x * x).sum())
    if x.size < 2 or sxx <= 0:
        return float("nan"), float("nan"), float("nan")
    c = float((x * y).sum()) / sxx
    res = y - c * x
    err = math.sqrt(float((res * res).sum()) / max(x.size - 1, 1) / sxx)
    tot = float(((y - y.mean()) ** 2).sum())
    r2 = 1 - float((res * res).sum()) / tot if tot > 0 else float("nan")
    return c, err, r2


# ============================================================================ spectra

@dataclass
class SpectrumFit:
    """Welch power spectrum of a series and its log-log slope eta over a middle band."""

    eta: float
    eta_err: float
    f: np.ndarray
    psd: np.ndarray
    band: tuple
    intercept: float = float("nan")

    def line(self, f):
        return 10 ** self.intercept * np.asarray(f, float) ** self.eta


def spectrum_slope(series, dt, band=None, nperseg=None):
    """Power spectrum of ``series`` sampled every ``dt`` (scipy.signal.welch, Hann window,
    linear detrend per segment) and the slope eta of log P against log f.

    The fit band defaults to the middle of the resolved range, from 4 times the lowest
    nonzero frequency to a quarter of the Nyquist frequency: the lowest bins carry few
    segments' worth of statistics and the top ones the aliasing and finite-difference
    roll-off of a sampled series. The spectrum is averaged in log-spaced bins before the
    straight-line fit, so that the many high-frequency bins do not outweigh the low ones.
    """
    x = np.asarray(series, float)
    x = x[np.isfinite(x)]
    if x.size < 32:
        raise ValueError(f"spectrum_slope: need >= 32 samples, got {x.size}")
    if nperseg is None:
        nperseg = int(2 ** max(6, math.floor(math.log2(x.size / 8))))
        nperseg = min(nperseg, x.size)
    f, p = scipy.signal.welch(x, fs=1.0 / dt, nperseg=nperseg, detrend="linear")
    f, p = f[1:], p[1:]
    if band is None:
        fnyq = 0.5 / dt
        band = (4 * f[0], fnyq / 4)
        if band[1] <= band[0] * 2:
            band = (f[0], fnyq)
    sel = (f >= band[0]) & (f <= band[1]) & (p > 0)
    lf, lp = np.log10(f[sel]), np.log10(p[sel])
    if lf.size < 3:
        raise ValueError("spectrum_slope: fewer than 3 frequencies in the fit band")
    nb = max(3, min(20, lf.size // 2))
    edges = np.linspace(lf.min(), lf.max() + 1e-12, nb + 1)
    which = np.digitize(lf, edges) - 1
    bx = np.array([lf[which == k].mean() for k in range(nb) if (which == k).any()])
    by = np.array([lp[which == k].mean() for k in range(nb) if (which == k).any()])
    (slope, icpt), cov = np.polyfit(bx, by, 1, cov=True) if bx.size > 3 else \
        (np.polyfit(bx, by, 1), np.full((2, 2), np.nan))
    return SpectrumFit(float(slope), float(np.sqrt(abs(cov[0, 0]))), f, p,
                       (float(band[0]), float(band[1])), float(icpt))


# ============================================================================ shear runs

def _shear_rows(info, kind):
    """Series rows of the shear stage of a run (mask), its stage index and results."""
    idx, res = info.result(kind)
    s = info.series
    if idx is None or "stage" not in s:
        return None, None, None
    return s["stage"] == idx, idx, res


def shear_table(runs, kind):
    """One row per run of a shear kind: nu (CVBC: the box's), v, N applied, steady means."""
    rows = []
    for r in runs:
        if kind not in r.kinds:
            continue
        mask, idx, res = _shear_rows(r, kind)
        st = r.stage(idx)
        row = {"path": r.path, "name": r.name, "mu": r.mu, "size": r.size_label,
               "seed": r.seed, "velocity": float(res.get("velocity", st.get("velocity",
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
        rows.append(row)
    return rows


# ============================================================================ figures

def _new_figure(w, h):
    fig = Figure(figsize=(w, h), dpi=110)
    FigureCanvasAgg(fig)
    return fig


def _save(fig, path):
    fig.savefig(path, dpi=110)
    return str(path)


_MU_COLOR = {0.0: "tab:blue", 0.5: "tab:red"}
_SIZE_MARKER = {"12x12": "o", "24x24": "s"}


def _mu_color(mu):
    return _MU_COLOR.get(round(mu, 6), "tab:green")


# -------------------------------------------------------------- scaling and accuracy

def plot_scaling(curves, path, title):
    """curves: {label: [(ranks, particle-steps/s, efficiency)]}; rate and efficiency
    against the rank count (used by scaling/strong.py and scaling/weak.py)."""
    fig = _new_figure(8, 3.4)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for label, pts in curves.items():
        p = np.array([q[0] for q in pts], float)
        a1.loglog(p, [q[1] / 1e6 for q in pts], "o-", label=label)
        a2.semilogx(p, [q[2] for q in pts], "o-", label=label)
    a1.set_xlabel("ranks")
    a1.set_ylabel("particle-steps / s (M)")
    a2.set_xlabel("ranks")
    a2.set_ylabel("parallel efficiency")
    a2.axhline(0.9, color="0.6", lw=0.8, ls="--")
    a2.set_ylim(0, 1.15)
    a1.legend(fontsize=8)
    fig.suptitle(title, fontsize=10)
    fig.tight_layout()
    return _save(fig, path)


def plot_speed_vs_error(rows, path):
    """rows: dicts with dt_over_tcol, cost (wall seconds per unit simulated time) and the
    errors (e_n, audit, observables' biases); error against cost, one curve each."""
    fig = _new_figure(8, 3.6)
    a1, a2 = fig.add_subplot(1, 2, 1), fig.add_subplot(1, 2, 2)
    for key, label in (("err_en", "|e_n error| (binary collision)"),
                       ("err_audit", "audit residual / work (CVBC)"),
                       ("err_sigma", "|bias of <sigma>| / <sigma>"),
                       ("err_Z", "|bias of <Z>| / <Z>"),
                       ("err_nu", "|bias of CFBC <nu>| / <nu>")):
        pts = [(r["cost"], r[key]) for r in rows if r.get(key) is not None
               and np.isfinite(r[key]) and r[key] > 0]
        if pts:
            c, e = zip(*sorted(pts))
            a1.loglog(c, e, "o-", label=label)
    from matplotlib.ticker import NullFormatter
    a1.xaxis.set_minor_formatter(NullFormatter())
    a1.set_xlabel("wall-clock s per unit simulated time (CVBC 24x24)")
    a1.set_ylabel("relative error")
    a1.axhline(0.01, color="0.6", lw=0.8, ls="--")
    a1.legend(fontsize=7)
    inv = [1.0 / r["dt_over_tcol"] for r in rows]
    a2.semilogx(inv, [r["rate"] / 1e6 for r in rows], "o-")
    a2.set_xlabel("t_col / dt")
    a2.set_ylabel("particle-steps / s (M)")
    fig.tight_layout()
    return _save(fig, path)


# ---------------------------------------------------------------------------- Fig 1

def _snapshot_frames(info):
    """Snapshots of the shear stage with contacts: [(step, series row index)]."""
    kind = "shear_cvbc" if "shear_cvbc" in info.kinds else "shear_cfbc"
    mask, idx, _ = _shear_rows(info, kind)
    s = info.series
    if mask is None or not info.run.snapshots:
        return []
    steps = s["step"]
    steady = _steady(mask)
    out, out_steady = [], []
    for snap in info.run.snapshots:
        k = int(np.clip(np.searchsorted(steps, snap), 0, steps.size - 1))
        if k > 0 and abs(steps[k - 1] - snap) <= abs(steps[k] - snap):
            k -= 1
        if s["stage"][k] == idx:
            out.append((snap, k))
            if steady[k]:
                out_steady.append((snap, k))
    # the start of a shear stage is the prestressed relaxed packing, not a state of the
    # flow: pick from the steady part when it has snapshots enough
    return out_steady if len(out_steady) >= 2 else out


def _wall_positions(info, row, kind_idx):
    """Wall grain (id, x, y, radius) at series row ``row``, rebuilt from /walls (final):
    the bottom wall is fixed; the top wall moved at the stage velocity in x and follows h
    in y (CFBC)."""
    w = info.run.walls
    if not w:
        return None
    s = info.series
    length = float(w["length"][0])
    x = np.array(w["x"], float)
    y = np.array(w["y"], float)
    top = np.asarray(w["side"]) == 1
    _, res = info.result(kind_idx)
    v = float(res.get("velocity", 0.0)) if res else 0.0
    # the last series row is the final state (write_final)
    dt_back = float(s["time"][-1] - s["time"][row])
    x[top] = np.mod(x[top] - v * dt_back, length)
    y[top] = y[top] - float(s["h"][-1]) + float(s["h"][row])
    wall_d = float(info.scene.get("walls", {}).get("grain_diameter", 1.0))
    return np.asarray(w["id"]), x, y, np.full(x.size, 0.5 * wall_d), length


def _draw_packing(ax, snap, walls, fn_ref, title):
    ids, x, y, r = snap["id"], snap["x"], snap["y"], snap["radius"]
    wid, wx, wy, wr, length = walls
    # grains, plus their periodic images near the seam (clipped by the axes)
    circles = []
    for dx in (-length, 0.0, length):
        near = (x + dx > -1.0) & (x + dx < length + 1.0)
        circles += [Circle((xi + dx, yi), ri)
                    for xi, yi, ri in zip(x[near], y[near], r[near])]
    ax.add_collection(PatchCollection(circles, facecolor="0.88", edgecolor="0.55",
                                      linewidths=0.3))
    wc = []
    for dx in (-length, 0.0, length):
        wc += [Circle((xi + dx, yi), ri) for xi, yi, ri in zip(wx, wy, wr)]
    ax.add_collection(PatchCollection(wc, facecolor="0.45", edgecolor="0.25",
                                      linewidths=0.3))
    ci, cj, fn = snap["contact_i"], snap["contact_j"], snap["fn"]
    pos = fn > 0
    ci, cj, fn = ci[pos], cj[pos], fn[pos]
    allid = np.concatenate([ids, wid])
    allx = np.concatenate([x, wx])
    ally = np.concatenate([y, wy])
    order = np.argsort(allid)
    allid, allx, ally = allid[order], allx[order], ally[order]
    pi = np.searchsorted(allid, ci)
    pj = np.searchsorted(allid, cj)
    valid = (pi < allid.size) & (pj < allid.size)
    valid[valid] &= (allid[pi[valid]] == ci[valid]) & (allid[pj[valid]] == cj[valid])
    pi, pj, fn = pi[valid], pj[valid], fn[valid]
    xi, yi, xj, yj = allx[pi], ally[pi], allx[pj], ally[pj]
    d = xj - xi
    d -= length * np.round(d / length)       # minimum image across the periodic seam
    # each contact as two halves, from each centre towards the other's nearest image:
    # a seam-crossing contact then shows on both sides of the box, each half clipped
    seg_a = np.stack([np.c_[xi, yi], np.c_[xi + 0.5 * d, 0.5 * (yi + yj)]], axis=1)
    seg_b = np.stack([np.c_[xj, yj], np.c_[xj - 0.5 * d, 0.5 * (yi + yj)]], axis=1)
    lw = 0.3 + 3.5 * np.clip(fn / fn_ref, 0, 1.5)
    ax.add_collection(LineCollection(np.concatenate([seg_a, seg_b]),
                                     linewidths=np.concatenate([lw, lw]), colors="k",
                                     capstyle="round"))
    ax.set_xlim(0, length)
    ax.set_ylim(wy.min() - wr.max(), wy.max() + wr.max())
    ax.set_aspect("equal")
    ax.set_xlabel("x / x0")
    ax.set_ylabel("y / x0")
    ax.set_title(title, fontsize=9)
    return int(fn.size)


def _contact_runs(runs, kind):
    """(run, shear-stage snapshot frames) of the runs of a shear kind that saved contact
    forces (``[output] contacts = true``)."""
    return [(r, _snapshot_frames(r)) for r in runs
            if kind in r.kinds and r.scene.get("output", {}).get("contacts")]


def fig_force_chains(runs, out_dir, notes):
    """Fig. 1 from the CVBC run with contacts closest to the paper's nu = 0.80."""
    cands = [(abs(r.series["nu"][frames[0][1]] - 0.80), r, frames)
             for r, frames in _contact_runs(runs, "shear_cvbc") if len(frames) >= 2]
    if not cands:
        notes.append("Fig. 1 skipped: no CVBC run with at least two shear-stage snapshots "
                     "saved with contacts (`[output] contacts = true`, `snapshot_every`).")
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
        title = (f"({lab}) step {step}, strain {s['strain'][k]:.3f}: Z = {s['Z'][k]:.2f}, "
                 f"sigma = {s['sigma'][k]:.2e}, N = {s['N'][k]:.2e}")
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


# ---------------------------------------------------------------------------- Fig 2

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
    the power law; "alt": {"Z_step" | "Z_nr": {"power", "jump"}} the same fits of the other
    coordination measures."""
    out = {}
    keys = sorted({(r["mu"], r["size"]) for r in rows})
    mus = sorted({k[0] for k in keys})
    for mu, size in keys + [(m, "all") for m in mus]:
        sel = [r for r in rows if r["mu"] == mu and (size == "all" or r["size"] == size)]
        if size == "all" and len({r["size"] for r in sel}) < 2:
            continue
        col = {k: np.array([r[k] for r in sel], float) for k in ("nu", "Z", "Z_step",
                                                                  "Z_nr", "N", "G")}
        nu = col["nu"]
        entry = {"n": len(sel), "n_nu": np.unique(np.round(nu, 6)).size,
                 "seeds": len({r["seed"] for r in sel})}
        entry.update(_z_fits(nu, col["Z"], n_boot))
        if "power" in entry:
            pw = entry["power"]
            entry["N_prop"] = fit_proportional(col["Z"] * np.clip(nu - pw.nu_c, 0, None),
                                               col["N"])
        entry["G_prop"] = fit_proportional(col["Z"], col["G"])
        entry["alt"] = {k: _z_fits(nu, col[k], n_boot) for k in ("Z_step", "Z_nr")
                        if np.isfinite(col[k]).sum() >= 4}
        out[(mu, size)] = entry
    return out


def fig_static(rows, fits, out_dir, notes):
    if not rows:
        notes.append("Fig. 2 skipped: no static sweep runs (relax / step_strain results).")
        return None
    fig = _new_figure(13, 9.5)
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
            ax.legend(fontsize=7, loc="lower right" if ax in (axZ, axA) else "upper left")
    for ax in (axZ, axA):
        ax.text(0.01, 0.98, "dotted: the paper's nu_c", transform=ax.transAxes, ha="left",
                va="top", fontsize=7, color="0.3")
    fig.suptitle("Static packings after compaction and relaxation (CVBC); error bars: "
                 "std over seeds", fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "fig2_static.png")


# ---------------------------------------------------------------------------- Fig 3

STEADY_FROM = 0.5   # the steady state is the second half of a shear stage (as its results)


def _steady(mask):
    """The rows of the second half of a stage (mask of the stage's rows)."""
    idx = np.flatnonzero(mask)
    keep = np.zeros_like(mask)
    keep[idx[int(idx.size * STEADY_FROM):]] = True
    return keep


def cvbc_spectra(runs):
    """{run path: SpectrumFit of sigma over the steady part of the CVBC stage}."""
    out = {}
    for r in runs:
        if "shear_cvbc" not in r.kinds:
            continue
        mask, _, _ = _shear_rows(r, "shear_cvbc")
        s = r.series
        if mask is None:
            continue
        mask = _steady(mask)
        if mask.sum() < 64:
            continue
        t = s["time"][mask]
        dt = float(np.median(np.diff(t)))
        # the stage's last row may come after a partial interval: keep uniform samples
        keep = np.r_[True, np.abs(np.diff(t) - dt) < 1e-6 * dt]
        try:
            out[r.path] = spectrum_slope(s["sigma"][mask][keep], dt)
        except ValueError:
            pass
    return out


def eta_by_point(table, spectra):
    """CVBC spectral slopes grouped over seeds by (box nu, v): n, mean, standard error
    (std of the seeds' eta / sqrt(n); NaN for one seed), range."""
    groups = {}
    for t in table:
        if t["path"] in spectra:
            groups.setdefault((round(t["nu_mean"], 3), t["velocity"]), []).append(
                spectra[t["path"]].eta)
    out = []
    for (nu, v), etas in sorted(groups.items()):
        e = np.asarray(etas, float)
        out.append({"nu": nu, "velocity": v, "n": e.size, "eta_mean": float(e.mean()),
                    "eta_sem": float(e.std(ddof=1) / np.sqrt(e.size)) if e.size > 1
                    else float("nan"), "eta_min": float(e.min()), "eta_max": float(e.max())})
    return out


def fig_cvbc(runs, table, spectra, out_dir, notes):
    if not table:
        notes.append("Fig. 3 skipped: no CVBC shear runs.")
        return None
    by_run = {r.path: r for r in runs}
    nus = sorted({round(row["nu_mean"], 3) for row in table})
    velocities = sorted({row["velocity"] for row in table})
    several_v = any(len({row["velocity"] for row in table if round(row["nu_mean"], 3) == n})
                    > 1 for n in nus)
    nrow = len(nus) + (1 if several_v else 0)
    fig = _new_figure(15, 3.0 * nrow + 0.6)
    axes = np.atleast_2d(fig.subplots(nrow, 3, squeeze=False))
    cmap = {v: c for v, c in zip(velocities, ("k", "tab:orange", "tab:purple", "tab:cyan",
                                              "tab:olive"))}
    for i, n in enumerate(nus):
        aZ, aS, aP = axes[i]
        for row in [t for t in table if round(t["nu_mean"], 3) == n]:
            r = by_run[row["path"]]
            mask, _, _ = _shear_rows(r, "shear_cvbc")
            s = r.series
            col = cmap.get(row["velocity"], "k")
            lab = f"v = {row['velocity']:g}, seed {row['seed']}"
            aZ.plot(s["strain"][mask], s["Z"][mask], lw=0.6, color=col, label=lab)
            aS.plot(s["strain"][mask], s["sigma"][mask], lw=0.6, color=col, label=lab)
            st = s["strain"][_steady(mask)]
            if st.size:
                for ax in (aZ, aS):
                    ax.axvspan(st[0], st[-1], color="0.9", zorder=0)
            sp = spectra.get(row["path"])
            if sp is None:
                aP.text(0.5, 0.5, "no spectrum: sigma is constant\n(or the steady part is "
                        "too short)" if np.ptp(s["sigma"][mask]) == 0 else
                        "no spectrum: steady part too short", transform=aP.transAxes,
                        ha="center", va="center", fontsize=8, color="0.3")
            else:
                aP.loglog(sp.f, sp.psd, lw=0.6, color=col, alpha=0.8, label=lab)
                fb = np.geomspace(*sp.band, 20)
                aP.loglog(fb, sp.line(fb), "--", color="tab:red" if col == "k" else col,
                          lw=1.4,
                          label=f"fit: eta = {sp.eta:.2f} ± {sp.eta_err:.2f}")
        aZ.set_ylabel("Z")
        aS.set_ylabel("sigma (shear stress on top wall)")
        aP.set_ylabel("P_sigma(f)")
        aZ.set_title(f"nu = {n:.3f}: coordination number", fontsize=9)
        aS.set_title(f"nu = {n:.3f}: shear stress", fontsize=9)
        aP.set_title(f"nu = {n:.3f}: spectrum of sigma in the shaded steady part",
                     fontsize=9)
        for ax in (aZ, aS):
            ax.set_xlabel("strain")
            ax.grid(alpha=0.3)
        aP.set_xlabel("frequency f (1/t0)")
        aP.grid(alpha=0.3, which="both")
        for ax in (aP, aZ):
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
    if several_v:
        zero = []
        for ax, key, name in ((axes[-1][0], "sigma", "<sigma>"), (axes[-1][1], "N", "<N>")):
            for n in nus:
                pts = sorted((t["velocity"], t[f"{key}_mean"], t[f"{key}_sem"])
                             for t in table if round(t["nu_mean"], 3) == n)
                if len(pts) < 2:
                    continue
                v, m, e = map(np.array, zip(*pts))
                pos = m > 0
                if not pos.all():
                    zero.append(f"{name} at nu = {n:.3f}, v = "
                                + ", ".join(f"{x:g}" for x in v[~pos]))
                if pos.sum() >= 1:
                    line = ax.errorbar(v[pos], m[pos], yerr=e[pos], fmt="o-", ms=4,
                                       capsize=2, label=f"nu = {n:.3f}")
                    if pos.sum() >= 2:   # a v^2 guide through the slowest point
                        vv = np.geomspace(v[pos][0], v[pos][-1], 10)
                        ax.plot(vv, m[pos][0] * (vv / vv[0]) ** 2, ":",
                                color=line[0].get_color(), lw=0.9)
            ax.set_xscale("log")
            ax.set_yscale("log")
            ax.set_xlabel("shear velocity v")
            ax.set_ylabel(name)
            ax.set_title(f"{name} against v (dotted: ∝ v^2 from the slowest run)", fontsize=9)
            ax.grid(alpha=0.3, which="both")
            if ax.get_legend_handles_labels()[0]:
                ax.legend(fontsize=7)
        axes[-1][2].set_visible(False)
        if zero:
            notes.append("Fig. 3: zero mean stress (not on the log axes): " +
                         "; ".join(zero))
    else:
        notes.append("Fig. 3: one shear velocity per solid fraction, so no mean-stress "
                     "against velocity panel.")
    fig.suptitle("CVBC shear (h fixed, top wall at velocity v); shaded: steady part "
                 "(second half) used for means and spectra", fontsize=10)
    fig.tight_layout()
    return _save(fig, Path(out_dir) / "fig3_cvbc.png")


# ---------------------------------------------------------------------------- Fig 4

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
        n_steady = sum(bool(t.get("steady", False)) for t in ts)
        p = {"N": n_app, "runs": len(ts), "steady": 2 * n_steady >= len(ts)}
        for key in ("nu", "Z"):
            m = np.array([t[key + "_mean"] for t in ts])
            p[key + "_mean"] = float(m.mean())
            p[key + "_std"] = float(np.mean([t[key + "_std"] for t in ts]))
            p[key + "_spread"] = float(m.std(ddof=1)) if m.size > 1 else float("nan")
        out.append(p)
    return out


def fig_cfbc(table, fits, out_dir, notes):
    if not table:
        notes.append("Fig. 4 skipped: no CFBC shear runs.")
        return None
    fig = _new_figure(12, 6.0)
    axn, axz = fig.subplots(1, 2)
    groups = sorted({(t["mu"], t["velocity"]) for t in table})
    markers = ["o", "s", "^", "D", "v"]
    for g, (mu, v) in enumerate(groups):
        sel = sorted((t for t in table if (t["mu"], t["velocity"]) == (mu, v)),
                     key=lambda t: t["N_applied"])
        col = _mu_color(mu)
        ls = "-" if v == min(t["velocity"] for t in table) else "--"
        mk = markers[g % len(markers)]
        pts = cfbc_points(sel)
        n_runs = max(p["runs"] for p in pts)
        kw = dict(fmt=mk + ls, color=col, ms=5, capsize=3, lw=0.9,
                  label=f"mu = {mu:g}, v = {v:g}" +
                        (f" (mean of up to {n_runs} runs)" if n_runs > 1 else ""))
        N = np.array([p["N"] for p in pts])
        bad = np.array([not p["steady"] for p in pts])
        for ax, key in ((axn, "nu"), (axz, "Z")):
            y = np.array([p[key + "_mean"] for p in pts])
            ax.errorbar(N, y, yerr=[p[key + "_std"] for p in pts], **kw)
            if n_runs > 1:     # the single runs, faint
                ax.plot([t["N_applied"] for t in sel], [t[key + "_mean"] for t in sel],
                        mk, color=col, ms=3, alpha=0.35, zorder=1)
            if bad.any():      # most runs not steady in the averaging window: white dot
                ax.plot(N[bad], y[bad], mk, color="w", ms=2.5, zorder=5)
    # keep the critical range readable: far-decompacted layers go to the bottom edge
    nu_all = np.array([t["nu_mean"] for t in table])
    lo = min(0.76, float(np.nanmin(nu_all[nu_all > 0.7])) - 0.01) if (nu_all > 0.7).any() \
        else None
    if lo is not None and (nu_all < lo).any():
        axn.set_ylim(lo, max(0.87, float(np.nanmax(nu_all)) + 0.01))
        for t in table:
            if t["nu_mean"] < lo:
                axn.annotate(f"<nu> = {t['nu_mean']:.2f}", (t["N_applied"], lo),
                             xytext=(t["N_applied"], lo + 0.012), ha="center", fontsize=7,
                             arrowprops=dict(arrowstyle="->", color="0.3"))
    mus = sorted({t["mu"] for t in table})
    for mu in mus:
        ref = PAPER["cfbc_nu_c"].get(round(mu, 6))
        if ref is not None:
            axn.axhline(ref, color=_mu_color(mu), ls=":", lw=0.9,
                        label=f"paper nu_c(mu={mu:g}) = {ref}")
        for key in ((mu, "all"), (mu, "24x24"), (mu, "12x12")):
            if key in fits and "power" in fits[key]:
                axn.axhline(fits[key]["power"].nu_c, color=_mu_color(mu), ls="-.", lw=0.8,
                            label=f"static fit nu_c(mu={mu:g}, {key[1]}) = "
                                  f"{fits[key]['power'].nu_c:.3f}")
                break
    pn = [p for p in PAPER["cfbc"]]
    axn.errorbar([p[2] for p in pn], [p[3] for p in pn], yerr=[p[4] for p in pn], fmt="*",
                 color="0.3", ms=9, mfc="none", capsize=3, label="paper (mu=0.5, v=1e-4)")
    axz.errorbar([p[2] for p in pn], [p[5] for p in pn], yerr=[p[6] for p in pn], fmt="*",
                 color="0.3", ms=9, mfc="none", capsize=3, label="paper (mu=0.5, v=1e-4)")
    for ax, lab, t in ((axn, "steady <nu> (± std)", "(a) steady solid fraction"),
                       (axz, "steady <Z> (± std)", "(b) coordination number")):
        ax.set_xscale("log")
        ax.set_xlabel("applied normal stress N")
        ax.set_ylabel(lab)
        ax.set_title(t, fontsize=10)
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=7, loc="upper center", bbox_to_anchor=(0.5, -0.14), ncol=2)
    fig.suptitle("CFBC shear: the layer's own solid fraction (second half of the stage; "
                 "white dot: most runs still drifting in that window)", fontsize=10)
    fig.tight_layout()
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
                     "saved with contacts (`[output] contacts = true`, `snapshot_every`).")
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
    fig = _new_figure(6.0 * len(chosen), 6.4)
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
                 f"mu = {mu:g}, v = {v_min:g} (line width ∝ fn / panel's max fn)",
                 fontsize=10)
    fig.tight_layout(rect=(0, 0, 1, 0.95))
    return _save(fig, Path(out_dir) / "fig4_cfbc_chains.png"), meta


# ============================================================================ report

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
                                [[_f(g["nu"], 3), f"{g['velocity']:g}", str(g["n"]),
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
              _f(t.get("nu_drift", np.nan), 4) + ("" if t.get("steady", False) else " (!)"),
              _pm(t["Z_mean"], t["Z_std"], 2), _f(t["Z_nr_mean"], 2)] + _paper_cfbc(t)
             for t in sorted(cf, key=lambda t: (t["mu"], t["velocity"], t["N_applied"]))]))
        md += ["", "nu drift: mean nu over the last quarter of the stage minus that over "
               "the third quarter; (!) marks a drift above max(3 sem, 0.002), i.e. a layer "
               "that has not reached its steady state within the stage."]
        bad = [t for t in cf if not t.get("steady", False)]
        if bad:
            notes.append(f"{len(bad)} CFBC run(s) not steady in the averaging window: " +
                         ", ".join(f"`{_label(t['path'])}` (nu "
                                   f"{t['nu_start']:.3f} at the first shear row, "
                                   f"{t['nu_min']:.3f}–{t['nu_max']:.3f} over the stage)"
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

    if notes:
        md += ["## Notes", ""] + [f"- {n}" for n in notes] + [""]
    path = out / "summary.md"
    path.write_text("\n".join(md))
    return {"figures": figures, "summary": str(path), "fits": fits, "notes": notes,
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
        col = {k: _group_mean(nu, [r[k] for r in sel]) for k in
               ("Z", "Z_nr", "Z_step", "N", "G", "converged")}
        u, _, _, c = col["Z"]
        for k in range(u.size):
            m = {key: (v[1][k], v[2][k]) for key, v in col.items()}
            tab.append([_f(mu, 2), size, _f(u[k], 3), int(c[k]), _pm(*m["Z"], 2),
                        _f(m["Z_nr"][0], 2), _pm(*m["Z_step"], 2), _pm(*m["N"]),
                        _pm(*m["G"]),
                        f"{int(round(m['converged'][0] * c[k]))}/{int(c[k])}"])
    md.append(_md_table(["mu", "size", "nu", "seeds", "Z", "Z_nr", "Z after step", "N",
                         "G", "converged"], tab))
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
    neg = [r for r in rows if np.isfinite(r["G"]) and r["G"] < 0 and r["Z_nr"] > 0]
    if neg:
        md.append(f"{len(neg)} rigid packing(s) (Z_nr > 0) with G < 0, i.e. the step's "
                  "stress change is below the relaxation's residual stress (relax deeper, "
                  "`ke_threshold`): " + ", ".join(f"`{_label(r['path'])}` "
                                                  f"(G {r['G']:.3g})" for r in neg[:8]))
        md.append("")
    return md
