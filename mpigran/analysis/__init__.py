"""Fits, spectra, figures and tables from run directories (``mpigran report``).

This package is the only part of mpigran that imports scipy and matplotlib. Figures use
matplotlib's object-oriented API on the Agg canvas (no pyplot, no global backend
switch), so the report runs headless and leaves a notebook's backend alone.

The figures follow the paper's (Aharonov & Sparks, SPEC §6):

- Fig. 1 force chains of a CVBC run at its most jammed and its loosest snapshot;
- Fig. 2 static Z, N, G against nu, with the paper's power law Z = A (nu - nu_c)^alpha and
  the jump form Z = Z_c + A (nu - nu_c)^alpha (SPEC §7), N ∝ Z (nu - nu_c), G ∝ Z;
- Fig. 3 CVBC series of Z and sigma against strain, stress spectra and their slope eta;
- Fig. 4 CFBC steady <nu> and <Z> against the applied normal stress N.

One module a concern:

- ``loading``  run directories (``RunInfo``, ``load_runs``), shear-stage rows, ``PAPER``;
- ``fits``     power law, jump form, bootstrap over seeds, proportional fits;
- ``spectra``  Welch spectra and their slope eta;
- ``tables``   static and shear tables, CFBC points grouped by N;
- ``plotting`` the Agg canvas, colours, packings with contact forces, scaling plots;
- ``static``   Fig. 2 and its fits;
- ``shear``    Fig. 1, 3, 4;
- ``rheology`` inertial and stiffness numbers, the fit of nu = nu_cs - a I^b;
- ``chains``   load-bearing contacts, chain and gas grains, gas islands, spanning;
- ``critical`` per-run I, kappa, mu_eff, eta and gas/chain means, the fit of nu(I)
  (SPEC §8);
- ``critical_figures`` their figures: nu(I), gas and chains, the gas islands;
- ``report``   ``report()``, summary.md and summary.json.

Everything a figure needs is computed by small functions (``load_runs``,
``static_table``, ``fit_power_law``, ``fit_jump``, ``bootstrap``, ``spectrum_slope``,
``shear_table``) that work without matplotlib being asked for anything.
"""
from .fits import (JumpFit, PowerLawFit, bootstrap, fit_jump, fit_power_law,
                   fit_proportional)
from .loading import PAPER, SHEAR, RunInfo, load_runs
from .plotting import plot_scaling, plot_speed_vs_error
from .rheology import InertialFit, fit_inertial, inertial_number, stiffness_number
from .chains import ChainSnapshot, run_means, snapshot_chains
from .critical import ETA_BAND, shear_measures
from .report import report
from .shear import fig_cfbc, fig_cfbc_chains, fig_cvbc, fig_force_chains
from .spectra import SpectrumFit, cvbc_spectra, eta_by_point, spectrum_slope
from .static import fig_static, static_fits
from .tables import Z_VARIANTS, cfbc_points, shear_table, static_table

__all__ = [
    "PAPER",
    "SHEAR",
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
    "eta_by_point",
    "cfbc_points",
    "Z_VARIANTS",
    "fig_force_chains",
    "fig_static",
    "fig_cvbc",
    "fig_cfbc",
    "fig_cfbc_chains",
    "plot_scaling",
    "plot_speed_vs_error",
    "report",
    "inertial_number",
    "stiffness_number",
    "fit_inertial",
    "InertialFit",
    "snapshot_chains",
    "run_means",
    "ChainSnapshot",
    "shear_measures",
    "ETA_BAND",
]
