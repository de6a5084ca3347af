"""Welch stress spectra and their log-log slope eta (Fig. 3)."""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import scipy.signal

from .loading import _shear_rows, _steady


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
            groups.setdefault((round(t["nu_mean"], 4), t["velocity"]), []).append(
                spectra[t["path"]].eta)
    out = []
    for (nu, v), etas in sorted(groups.items()):
        e = np.asarray(etas, float)
        out.append({"nu": nu, "velocity": v, "n": e.size, "eta_mean": float(e.mean()),
                    "eta_sem": float(e.std(ddof=1) / np.sqrt(e.size)) if e.size > 1
                    else float("nan"), "eta_min": float(e.min()), "eta_max": float(e.max())})
    return out
