"""The integrator's pass skips tracking the displacements while a bound rules a rebuild
out (``integrate.grown_bound``): the rebuilds, and so every bit, must be those of a run
that tracks them at every step.

The bound after a tracked pass is the largest displacement; each step adds dt times the
largest drift speed. ``bound_safe`` must say "no rebuild" only where ``rebuild_needed``
says so for every set of displacements no longer than the bound."""
import numpy as np

import mpigran.engine as engine_mod
from mpigran.domain import self_world
from mpigran.kernels import layout as K
from mpigran.kernels.integrate import (bound_safe, grown_bound, rebuild_needed, N_EXT)
from mpigran.kernels.loop import REBUILD, DONE
from mpigran.simulation import Simulation
from scenes import assert_same_run, sheared_layer

SKIN = 0.2
CAP = 0.7


def walls(shift=(0.0, 0.0)):
    """Two walls at their build positions, the top one moved by ``shift`` (dx, dy)."""
    w = np.zeros((2, K.NW))
    w[1, K.WY] = w[1, K.WYREF] = 20.0
    w[1, K.WOFF] += shift[0]
    w[1, K.WY] += shift[1]
    return w


def worst_extremes(D):
    """The extremes of four displacements of length D along +-x and +-y: the largest
    box diagonal and squared length any displacements within D can give."""
    ext = np.empty(N_EXT)
    ext[:4] = D
    ext[4] = D * D
    ext[5] = 0.0
    return ext


def test_bound_safe_never_rules_out_a_rebuild_the_extremes_would_ask_for():
    seen_safe = seen_needed = 0
    for shift in ((0.0, 0.0), (0.03, 0.0), (0.0, -0.05), (0.08, 0.06)):
        wst = walls(shift)
        for D in np.linspace(0.0, 0.2, 4001):
            safe = bound_safe(D, wst, SKIN, CAP)
            # every displacement set within D is at most as far as the worst one, and
            # the wall test reads the largest length alone: the worst set decides
            needed = rebuild_needed(worst_extremes(D), wst, SKIN, CAP)
            assert not (safe and needed), (shift, D)
            seen_safe += safe
            seen_needed += needed
    # not vacuous: both answers occur, and the bound is not merely always False
    assert seen_safe > 1000 and seen_needed > 1000
    # with the walls at rest it holds to within the margin of half the skin (LAMMPS's
    # rule, which the box-diagonal test can only relax)
    assert bound_safe(0.5 * SKIN * (1 - 1e-6), walls(), SKIN, CAP)
    assert not bound_safe(0.5 * SKIN * (1 + 1e-6), walls(), SKIN, CAP)


def test_grown_bound_covers_a_step_at_the_largest_speed():
    wst = walls()
    L, dt = 40.0, 0.02
    for D, v in ((0.0, 0.0), (0.01, 0.3), (0.09, 5.0)):
        g = grown_bound(D, v * v, wst, dt, L)
        assert g >= D + dt * v
        # and by no more than the rounding slack: 2^-48 of the extent
        assert g - (D + dt * v) <= 1e-9 * dt * v + 2.0 ** -48 * (L + 20.0) * 2


def run(tmp_path, label, monkeypatch, one_by_one):
    """The sheared layer run through the engine's loop as it is, or one step a call:
    each call then opens with ``open_step`` and tracks its only step's displacements."""
    real = engine_mod._advance

    def stepwise(*args):
        args = list(args)
        n, phase = args[16], args[17]
        done = untracked = 0
        moved2 = 0.0
        for k in range(n):
            args[16], args[17] = 1, (phase if k == 0 else 0)
            d, status, moved2, u = real(*args)
            done += d
            untracked += u
            if status == REBUILD:
                return done, REBUILD, moved2, untracked
        return done, DONE, moved2, untracked

    monkeypatch.setattr(engine_mod, "_advance", stepwise if one_by_one else real)
    sim = Simulation(sheared_layer("shear_cvbc", steps=1500), tmp_path / label,
                     world=self_world(), progress=False)
    sim.run()
    out = (sim.engine.rebuilds, sim.engine.untracked_steps, sim.engine.step)
    sim.close()
    return tmp_path / label, out


def test_untracked_passes_rebuild_on_the_same_steps(tmp_path, monkeypatch):
    loop_dir, (loop_builds, loop_untracked, steps) = run(tmp_path, "loop", monkeypatch,
                                                         False)
    step_dir, (step_builds, step_untracked, _) = run(tmp_path, "stepwise", monkeypatch,
                                                     True)
    # not vacuous: the loop skipped the tracking on many steps, with many rebuilds
    # between them; the stepwise run never did
    assert step_untracked == 0
    assert loop_untracked > steps // 4, (loop_untracked, steps)
    assert loop_builds > 10
    assert loop_builds == step_builds
    assert_same_run(loop_dir, step_dir, "bound-skipping loop vs tracking every step")
