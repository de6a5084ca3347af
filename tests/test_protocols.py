"""The paper's protocols end to end (issue 4's "must show"), on the paper's 12x12 grains."""
import json
import math
import os
import subprocess
import sys

import numpy as np
import pytest

from mpigran.domain import self_world
from mpigran.io import open_run
from mpigran.kernels import layout as K
from mpigran.simulation import Simulation

from scenes import assert_same_run, compacted_layer


def static_scene(nu, mu, extra_stages="", n_side=12):
    return compacted_layer("static", nu, n_side=n_side, contact=f"mu = {mu}",
                           stages='[[stages]]\ntype = "relax"\n' + extra_stages)


def run(scene, out, until_step=None, world=None):
    sim = Simulation(scene, out, world=world or self_world(), progress=False)
    finished = sim.run(until_step=until_step)
    sim.close()
    return sim, finished


def results(out):
    return open_run(out).results


STATIC_PROTOCOL = '[[stages]]\ntype = "relax"\n[[stages]]\ntype = "step_strain"\n'


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_static_protocol_loose_and_dense(tmp_path, mu):
    """The static protocol (compact -> relax -> step_strain, issue 4) ends with no contact
    well below nu_c and with a stressed packing well above (paper, Fig. 2).

    At the end of the relaxation, frictional grains below nu_c still touch with
    vanishing overlaps (~1e-9; Z ~ 1-2 here): chains and arches held by their
    tangential springs. The model is positively homogeneous of degree one near touching
    (linear springs, Coulomb friction), so such a self-stressed structure relaxes
    self-similarly and its overlaps decay without opening. The step strain (1e-5:
    displacements ~1e-4 against overlaps ~1e-9) breaks them. Frictionless grains end
    with Z = 0, N = 0 exactly on every seed; frictional ones on most (4 of these 6
    seeds), and on the others a single marginal contact survives (one pair, or one grain
    on a wall: N ~ 3e-10) — no rigid cluster (Z_nr = 0), stress and elastic energy
    negligible against the dense packing's."""
    d = tmp_path / "dense"
    run(compacted_layer("static", 0.88, seed=1, contact=f"mu = {mu}",
                        stages=STATIC_PROTOCOL), d)
    r = open_run(d)
    dense = r.results["2_step_strain"]
    assert dense["converged"] and abs(r.series["nu"][-1] - 0.88) < 1e-12
    assert dense["Z"] > 3.0 and dense["N"] > 1e-4 and dense["G"] > 0.0
    e_dense = r.series["energy_elastic"][-1]
    exact = 0
    for seed in range(1, 7):
        d = tmp_path / f"loose{seed}"
        run(compacted_layer("static", 0.78, seed=seed, contact=f"mu = {mu}",
                            stages=STATIC_PROTOCOL), d)
        r = open_run(d)
        relaxed, end, s = r.results["1_relax"], r.results["2_step_strain"], r.series
        assert relaxed["converged"] and end["converged"]
        assert abs(s["nu"][-1] - 0.78) < 1e-12, "the measured nu is the requested one"
        assert relaxed["Z_nr"] == 0.0 and end["Z_nr"] == 0.0, seed
        assert end["Z"] < 0.05, (seed, end["Z"])       # at most ~one pair of 144 grains
        assert abs(end["N"]) < 1e-6 * dense["N"] and abs(end["N_bottom"]) < 1e-6 * dense["N"]
        assert s["energy_elastic"][-1] < 1e-9 * e_dense
        exact += end["Z"] == 0.0 and end["N"] == 0.0 and end["N_bottom"] == 0.0 \
            and s["energy_elastic"][-1] == 0.0
    assert exact == 6 if mu == 0.0 else exact >= 3, exact


def test_shear_modulus_independent_of_step(tmp_path):
    """G = delta(sigma)/eps is the same for eps = 1e-6, 1e-5, 1e-4 within 5% (linear
    response; SPEC §2), three steps applied one after another on one relaxed packing.
    At the default settings: the residual stress of a phase ended by the KE test alone
    (~3e-7 at 1e-14 per grain) exceeds G eps = 2e-7 at eps = 1e-6; SPEC §8's drift test
    ends each phase when the stress has settled, to G_err <= 1% of G."""
    steps = "".join(f'[[stages]]\ntype = "step_strain"\nstrain = {e}\n'
                    for e in (1e-6, 1e-5, 1e-4))
    run(static_scene(0.88, 0.5, steps), tmp_path)
    res = results(tmp_path)
    G = [res[f"{i}_step_strain"]["G"] for i in (2, 3, 4)]
    assert all(r["converged"] and r["G_err"] <= 0.01 * abs(r["G"])
               for k, r in res.items() if "step_strain" in k)
    assert min(G) > 0
    assert max(G) / min(G) < 1.05, G


def test_cfbc_wall_settles_where_grains_carry_the_applied_stress(tmp_path):
    """Under CFBC the mean normal stress of the grains on the top wall equals the applied
    N within its (block-averaged) standard error: the wall's mean acceleration vanishes
    in a steady state, M <dv/dt> = <F_y> - N l."""
    N = 1e-3
    scene = static_scene(0.84, 0.5, f"""
[[stages]]
type = "shear_cfbc"
normal_stress = {N}
velocity = 1e-3
steps = 40000
""")
    run(scene, tmp_path)
    r = results(tmp_path)["2_shear_cfbc"]
    assert abs(r["N_mean"] - N) < 3 * r["N_sem"] + 1e-3 * N, (r["N_mean"], r["N_sem"])
    # h settled: the spread of h is small against h
    assert r["h_std"] < 0.05 * r["h_mean"]


RAMP_N = 1e-6


def ramp_scene():
    # 12x12 at nu = 0.84 relaxed: the grains push on the top wall with N ~ 1e-3, a
    # thousand times the applied 1e-6; ramp over 2000 time units, run for 3000
    return static_scene(0.84, 0.5, f"""
[[stages]]
type = "shear_cfbc"
normal_stress = {RAMP_N}
velocity = 1e-3
time = 3000.0
ramp_time = 2000.0
""").with_overrides(["stages.1.max_steps=20000", "output.checkpoint_every=2000"])


def test_cfbc_ramp_starts_at_the_grains_stress_and_ends_at_N(tmp_path):
    """SPEC §7: a CFBC stage started far from balance launches the wall. Without a ramp
    the grains' stress (~1e-3 here) throws the wall off at once under N = 1e-6: h grows
    several times and the grains stop touching it. With ramp_time the applied stress
    starts at the grains' stress and goes geometrically to N: the layer dilates slowly,
    the grains keep carrying the applied stress, and the stage ends at N. Interrupted
    mid-ramp and restarted, the run is bitwise the uninterrupted one."""
    def shear_series(out, ramp):
        run(ramp_scene().with_overrides([f"stages.2.ramp_time={ramp}"]), out)
        s = open_run(out).series
        st = s["stage"] == 2
        return s["h"][st], s["N"][st], s["step"][st], s["time"][st] - s["time"][st][0]

    h, n, _, _ = shear_series(tmp_path / "no_ramp", 0.0)
    assert n[0] > 100 * RAMP_N
    assert h.max() > 2 * h[0] and np.median(n[1:]) == 0.0      # launched, left behind
    h, n, steps, t = shear_series(tmp_path / "full", 2000.0)
    assert h.max() < 1.1 * h[0] and h[-1] > h[0]                   # dilated, slowly
    # halfway through the ramp the applied stress is sqrt(N0 N); the grains carry it
    mid = int(np.searchsorted(t, 1000.0))
    n_mid = math.sqrt(n[0] * RAMP_N)
    assert n_mid / 3 < np.median(n[mid - 2:mid + 3]) < 3 * n_mid
    cut = tmp_path / "cut"
    _, finished = run(ramp_scene().with_overrides(["stages.2.ramp_time=2000.0"]), cut,
                      until_step=int(steps[0]) + 20000)
    assert not finished
    sim = Simulation(None, None, world=self_world(), progress=False,
                     restart=str(cut / "checkpoint.h5"))
    assert sim.run()
    sim.close()
    assert sim.engine.walls.state[1, K.WNSTRESS] == RAMP_N
    assert_same_run(tmp_path / "full", cut)


def test_cfbc_ramp_does_not_depend_on_the_output_interval(tmp_path):
    """The ramp's applied stress is a function of the step alone (RAMP_BLOCKS equal steps
    over ramp_time), not of series_every: a ramp of 500 time units (~10^4 steps) with rows
    every 100 and every 5000 steps gives bitwise the same layer (the relax, which decides
    at output steps, runs to its 20000-step limit in both). Held over 5000-step output blocks instead,
    the stress fell from the grains' ~1e-3 to N in two jumps."""
    scene = ramp_scene().with_overrides(["stages.2.ramp_time=500.0", "stages.2.time=600.0",
                                         "output.checkpoint_every=0",
                                         "stages.1.ke_threshold=1e-300"])
    run(scene, tmp_path / "fine")
    run(scene.with_overrides(["output.series_every=5000"]), tmp_path / "coarse")
    fine, coarse = open_run(tmp_path / "fine"), open_run(tmp_path / "coarse")
    for k in fine.final:
        assert np.array_equal(fine.final[k], coarse.final[k]), k
    h = fine.series["h"][fine.series["stage"] == 2]
    assert h.max() < 1.1 * h[0]


def _audit(tmp_path, dt, mu):
    scene = static_scene(0.84, mu, """
[[stages]]
type = "shear_cvbc"
velocity = 0.01
time = 400.0
""").with_overrides([f"run.dt={dt}"])
    out = tmp_path / f"dt{dt}"
    run(scene, out)
    s = open_run(out).series
    st = s["stage"] == 2
    work = s["work_walls"][st] - s["work_walls"][st][0]
    res = s["audit_residual"][st] - s["audit_residual"][st][0]
    return abs(res[-1]) / abs(work[-1]), work[-1]


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_energy_audit_residual_small_and_falling_with_dt(tmp_path, mu):
    """Work of the walls = kinetic + elastic change + dashpot + slip + viscous + opening
    losses. Every loss is booked as the step-averaged work of its force, which is how
    velocity Verlet moves energy, so the balance is a consistency check of the discrete
    scheme: its residual is O(dt) or better (SPEC §7) and at the default dt below 1% of
    the work of the walls (issue 6)."""
    tc = math.pi / math.sqrt(2 - 0.25)
    r50, w50 = _audit(tmp_path, tc / 50, mu)
    r100, w100 = _audit(tmp_path, tc / 100, mu)
    assert w50 > 0 and w100 > 0
    assert r50 < 0.01, r50
    assert r100 < r50, (r50, r100)


RESTART_STAGES = """
[[stages]]
type = "shear_cvbc"
velocity = 0.05
steps = 3000
"""


def test_restart_is_bitwise_on_one_rank(tmp_path):
    scene = static_scene(0.84, 0.5, RESTART_STAGES).with_overrides(
        ["stages.1.max_steps=3000", "output.checkpoint_every=500"])
    run(scene, tmp_path / "full")
    sim, finished = run(scene, tmp_path / "cut", until_step=9000)
    assert not finished
    sim2 = Simulation(None, None, world=self_world(), progress=False,
                      restart=str(tmp_path / "cut" / "checkpoint.h5"))
    assert sim2.run()
    sim2.close()
    assert_same_run(tmp_path / "full", tmp_path / "cut")


MPIEXEC = os.path.join(os.path.dirname(sys.executable), "mpiexec")


@pytest.mark.skipif(not os.path.exists(MPIEXEC), reason="no mpiexec beside this Python")
def test_restart_on_two_ranks_equals_uninterrupted(tmp_path):
    scene = static_scene(0.84, 0.5, RESTART_STAGES).with_overrides(
        ["stages.1.max_steps=3000"])
    run(scene, tmp_path / "full")
    run(scene, tmp_path / "cut", until_step=9000)
    r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "mpigran", "run",
                        "--restart", str(tmp_path / "cut" / "checkpoint.h5"), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert_same_run(tmp_path / "full", tmp_path / "cut")
    # the run file says which rank counts made it, and so does its ledger record
    run_cut = open_run(tmp_path / "cut")
    assert run_cut.attrs["ranks"] == 1
    assert json.loads(run_cut.attrs["ranks_by_attempt"]) == [1, 2]
    from mpigran.ledger import record
    assert record(tmp_path / "cut")["ranks_by_attempt"] == [1, 2]


def test_bad_scene_one_line_error_and_nothing_written(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[grains]\ncount = -3\n[box]\nsolid_fraction = 0.8\n'
                   '[[stages]]\ntype = "relax"\n')
    out = tmp_path / "out"
    r = subprocess.run([sys.executable, "-m", "mpigran", "run", str(bad), "--out", str(out)],
                       capture_output=True, text=True, timeout=120)
    assert r.returncode == 2
    assert len(r.stderr.strip().splitlines()) == 1 and "grains.count" in r.stderr
    assert not out.exists()


# ---------------------------------------------------------------- step strain end rule
# SPEC §8: each held-wall phase of the step strain ends when the KE test holds and the
# wall shear stress has stopped drifting over a window of at least the slowest mode's
# period; G_err bounds what the remaining drift leaves in G; converged = false when it
# exceeds 1% of |G|. The issue that asked for it: at the KE test alone (1e-14 per grain)
# the wall stress of a 12x12 packing at nu = 0.88 still moves by 1e-7 - 4e-7 between the
# two readings, against G eps ~ 2e-7 at eps = 1e-6.

REL = 0.01                      # the rule's 1%
# the reference: a KE threshold eight orders of magnitude deeper and a drift tolerance
# a hundred times tighter than the defaults (and the floor far below either)
REFERENCE = ["stages.2.ke_threshold=1e-22", "stages.2.drift_tolerance=1e-5",
             "stages.2.drift_floor=1e-9"]


def step_strain_scene(mu, strain=1e-6, overrides=(), seed=3):
    return compacted_layer("step", 0.88, seed=seed, contact=f"mu = {mu}",
                           stages=STATIC_PROTOCOL + f"strain = {strain}\n"
                           ).with_overrides(list(overrides))


@pytest.fixture(scope="module")
def step_runs(tmp_path_factory):
    """Runs by (mu, variant), each done once for the module."""
    cache = {}
    variants = {"default": [], "reference": REFERENCE, "ke_only": ["stages.2.drift_tolerance=0"]}

    def get(mu, variant):
        if (mu, variant) not in cache:
            d = tmp_path_factory.mktemp(f"step_{mu}_{variant}")
            run(step_strain_scene(mu, overrides=variants[variant]), d)
            cache[mu, variant] = (results(d)["2_step_strain"],
                                  (d / "log.txt").read_text())
        return cache[mu, variant]
    return get


@pytest.mark.parametrize("mu", [0.0, 0.5])
def test_step_strain_default_G_within_1pct_of_converged_reference(step_runs, mu):
    """At the default settings G lies within 1% of a tightly converged reference from
    the same relaxed packing at the same strain, G_err is reported and at most 1% of |G|,
    and it bounds the actual difference."""
    res, log = step_runs(mu, "default")
    ref, _ = step_runs(mu, "reference")
    assert res["converged"] and ref["converged"], (res, ref)
    assert res["converged_before"] and res["converged_after"]
    assert ref["G"] > 0
    assert abs(res["G"] - ref["G"]) <= REL * ref["G"], (res["G"], ref["G"])
    assert 0 < res["G_err"] <= REL * abs(res["G"]), res["G_err"]
    assert abs(res["G"] - ref["G"]) <= res["G_err"] + ref["G_err"], (res, ref)
    assert ref["G_err"] < res["G_err"]
    assert res["steps_before"] > 0 and res["steps_after"] > 0
    assert res["steps_before"] + res["steps_after"] == res["steps"]
    assert res["eps"] == 1e-6 and "sigma0" in res
    assert "warning" not in log


def test_drift_test_changes_the_outcome(step_runs):
    """With the drift test off (drift_tolerance = 0: the KE test alone, the rule before
    SPEC §8) G is off by far more than 1%: the issue's drift of 1e-7 - 4e-7 per phase
    against G eps ~ 2e-7 at eps = 1e-6 is an error of order 100% of G, two orders of
    magnitude above the 1% the default rule keeps. Its own G_err shows it: converged =
    false with a warning."""
    ke_only, log = step_runs(0.5, "ke_only")
    ref, _ = step_runs(0.5, "reference")
    assert abs(ke_only["G"] - ref["G"]) > REL * ref["G"], (ke_only["G"], ref["G"])
    assert ke_only["G_err"] > REL * abs(ke_only["G"])
    assert abs(ke_only["G"] - ref["G"]) <= ke_only["G_err"] + ref["G_err"]
    assert not ke_only["converged"]
    assert "warning: stage 2 (step_strain)" in log and "G_err above 1%" in log
    default, _ = step_runs(0.5, "default")
    assert default["steps"] > ke_only["steps"]       # what the rule costs


def test_step_strain_cut_short_by_max_steps_is_not_converged(tmp_path, capsys):
    """A phase that reaches max_steps ends there, unsettled: converged = false and a
    warning naming the phase, in the log and on stderr; G and G_err are still reported."""
    n = 700
    run(step_strain_scene(0.5, overrides=[f"stages.2.max_steps={n}"]), tmp_path)
    res = results(tmp_path)["2_step_strain"]
    assert res["steps_before"] == n and res["steps_after"] == n and res["steps"] == 2 * n
    assert not res["converged_before"] and not res["converged_after"]
    assert not res["converged"]
    assert math.isfinite(res["G"]) and res["G_err"] >= 0
    log = (tmp_path / "log.txt").read_text()
    for phase in ("before", "after"):
        assert f"warning: stage 2 (step_strain): the {phase}-step phase stopped at " \
               f"max_steps {n}" in log
    assert "the before-step phase stopped" in capsys.readouterr().err


def _stage_start(out, stage):
    s = open_run(out).series
    return int(s["step"][s["stage"] == stage - 1].max())


def test_restart_inside_step_strain_phases_is_bitwise(tmp_path):
    """A run cut inside the before phase (at a step between outputs), exactly at the
    affine step, and inside the after phase continues to the same run, bit for bit: the
    window's readings and the phase bookkeeping live in the checkpoint. The cuts inside
    the phases lie less than a window before the phase's end, where the readings taken
    before the cut decide when it ends."""
    scene = step_strain_scene(0.5, strain=1e-5)
    run(scene, tmp_path / "full")
    full = results(tmp_path / "full")["2_step_strain"]
    start = _stage_start(tmp_path / "full", 2)
    before, after = full["steps_before"], full["steps_after"]
    assert before > 2 * 100 and after > 2 * 100
    every = scene.output.series_every
    cuts = {"in_before": start + before - 2 * every - 37, "at_step": start + before,
            "in_after": start + before + after - 3 * every}
    for label, step in cuts.items():
        d = tmp_path / label
        _, finished = run(scene, d, until_step=step)
        assert not finished
        sim = Simulation(None, None, world=self_world(), progress=False,
                         restart=str(d / "checkpoint.h5"))
        assert sim.run()
        sim.close()
        assert_same_run(tmp_path / "full", d, label)
        assert results(d)["2_step_strain"] == full, label


@pytest.mark.skipif(not os.path.exists(MPIEXEC), reason="no mpiexec beside this Python")
def test_step_strain_on_two_ranks_equals_one(tmp_path):
    """The end rule reads globally reduced wall forces: the same phases, G and G_err on
    two ranks as on one."""
    from scenes import write_scene
    scene = step_strain_scene(0.5, strain=1e-5)
    run(scene, tmp_path / "one")
    path = write_scene(tmp_path / "scene.toml", scene)
    r = subprocess.run([MPIEXEC, "-n", "2", sys.executable, "-m", "mpigran", "run", str(path),
                        "--out", str(tmp_path / "two"), "--quiet"],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr
    assert open_run(tmp_path / "two").attrs["ranks"] == 2
    assert_same_run(tmp_path / "one", tmp_path / "two")
    assert results(tmp_path / "two")["2_step_strain"] == results(tmp_path / "one")["2_step_strain"]
