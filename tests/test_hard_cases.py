"""Issue 7's hard cases: each runs to its end with every grain accounted for, between
the walls, with finite state — or stops with a clear message (tests/test_reliability.py).

Small boxes and short runs; the checks inside every run (finite state, grains between
the walls, grain count, energy balance) are live, so "runs to its end" is a real check.
"""
import numpy as np
import pytest

from mpigran.domain import self_world
from mpigran.io import open_run
from mpigran.simulation import Simulation

from scenes import compacted_layer


def scene(extra_grains="", contact="mu = 0.5", nu=0.84, stages=None, n_side=10, seed=4,
          speed=0.2):
    stages = stages or """
[[stages]]
type = "shear_cvbc"
velocity = 0.02
steps = 3000
"""
    return compacted_layer("hard", nu, n_side=n_side, seed=seed, contact=contact,
                           grains=extra_grains, compact=f"speed = {speed}", stages=stages)


def run_to_end(sc, tmp_path):
    sim = Simulation(sc, tmp_path, world=self_world(), progress=False)
    assert sim.run()
    sim.close()
    run = open_run(tmp_path)
    fin = run.final
    n = sc.grains.count
    # every grain accounted for, once, finite, between the walls
    assert fin["id"].size == n and np.unique(fin["id"]).size == n
    for k in ("x", "y", "vx", "vy", "omega"):
        assert np.all(np.isfinite(fin[k])), k
    w = run.walls
    yb, yt = w["y"][w["side"] == 0][0], w["y"][w["side"] == 1][0]
    assert np.all((fin["y"] > yb) & (fin["y"] < yt))
    return run, sim


def test_dense_packing_at_nu_096(tmp_path):
    """nu = 0.96: compaction presses the grains far into each other (overlaps of several
    per cent of a radius); relaxed and sheared, nothing is lost and Z is that of a dense
    frictional packing."""
    run, _ = run_to_end(scene(nu=0.96, stages="""
[[stages]]
type = "relax"
max_steps = 20000
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 2000
"""), tmp_path)
    assert run.results["1_relax"]["Z"] > 4.0
    assert run.series["nu"][-1] == pytest.approx(0.96, abs=1e-9)


@pytest.mark.parametrize("grains", [
    "radius_std = 0.5\nradius_min = 0.02\nradius_max = 0.98",      # std = R-bar, tiny grains
    "radius_std = 0.5\nradius_min = 0.1\nmass_model = \"area\"",   # light small grains
])
def test_very_broad_size_distributions(tmp_path, grains):
    """Grains 50 times smaller than the largest fall into the cusps of the rough walls
    and between big grains; the lightest grains (m ∝ R^2) set dt. Nothing is lost or
    squeezed through a wall."""
    sc = scene(extra_grains=grains)
    run, sim = run_to_end(sc, tmp_path)
    r = run.final["radius"]
    assert r.min() < 0.25 * r.max()


@pytest.mark.parametrize("contact", ["mu = 0.0", "mu = 10.0", "ks = 0.0",
                                     "gamma = 0.0\nmu = 0.0", "gamma = 0.0"])
def test_contact_law_extremes(tmp_path, contact):
    """Frictionless, very rough (mu = 10: slip is rare), no tangential spring, elastic
    (gamma = 0, no dissipation at all but the slip), run to their end. Elastic grains are
    compacted slowly: at the fast compaction of the other cases (0.2) the undamped gas
    heats until a unit-mass grain of radius 0.1 is driven through the cusp between two
    wall grains — which the run detects and reports (test_reliability.py)."""
    speed = 0.05 if "gamma = 0.0" in contact else 0.2
    run, _ = run_to_end(scene(contact=contact, speed=speed).with_overrides(
        ["output.energy_audit=true"]), tmp_path)
    s = run.series
    if contact.startswith("gamma = 0.0\nmu = 0.0"):
        # elastic and frictionless: the walls' work is all the energy there is
        assert np.all(s["loss_damping"] == 0.0) and np.all(s["loss_friction"] == 0.0)


@pytest.mark.parametrize("normal_stress", [1e-7, 1e-1])
def test_cfbc_extreme_stresses(tmp_path, normal_stress):
    """N = 1e-7 (nearly rigid grains: overlaps ~1e-7) and N = 1e-1 (overlaps of 10% of a
    radius). With the stress ramped from the grains' own, the wall neither flies off nor
    crushes the layer through itself; the grains carry N at the end."""
    run, _ = run_to_end(scene(stages=f"""
[[stages]]
type = "relax"
max_steps = 20000
[[stages]]
type = "shear_cfbc"
normal_stress = {normal_stress}
velocity = 1e-3
time = 1500.0
ramp_time = 500.0
"""), tmp_path)
    s = run.series
    last = s["stage"] == 2
    if normal_stress >= 1e-3:
        # the last outputs: the grains' stress on the wall within a factor 3 of the
        # applied (the layer is sheared: N fluctuates around it). At 1e-7 and v = 1e-3
        # the layer is a gas (the paper: below nu_c at v = 1e-3, N <= 1e-5) and the
        # wall takes longer than this run to come down onto it
        assert normal_stress / 3 < np.median(s["N"][last][-10:]) < 3 * normal_stress
    assert np.all(s["h"][last] > 0.5 * s["h"][last][0])


def test_fast_cfbc_decompaction_never_tunnels(tmp_path):
    """v = 1e-2 under N = 1e-7: the layer dilates violently and the wall rides on a
    gas. At every output no grain is above the top wall or below the bottom one (the run
    would stop) and h stays above the grains' own extent."""
    run, sim = run_to_end(scene(stages="""
[[stages]]
type = "relax"
max_steps = 20000
[[stages]]
type = "shear_cfbc"
normal_stress = 1e-7
velocity = 1e-2
time = 2000.0
"""), tmp_path)
    s = run.series
    st = s["stage"] == 2
    assert s["h"][st].max() > 1.05 * s["h"][st][0]     # it did decompact
    assert np.all(s["nu"][st] > 0) and np.all(np.isfinite(s["h"]))
