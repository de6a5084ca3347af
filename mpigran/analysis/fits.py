"""Fits of the static sweep: the paper's power law Z = A (nu - nu_c)^alpha, the jump
form Z = Z_c + A (nu - nu_c)^alpha (SPEC §7), bootstrap over seeds, y = c x."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.optimize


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
