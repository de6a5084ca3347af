"""The storage order of the grains and the way histories cross a rebuild decide no bit.

Grains are re-sorted into the global order only every ``engine.SORT_EVERY`` builds. At
every rebuild the shear histories are carried from the old pair list into the new one
by rows (``carry_pair_history``); when the rows moved (a sort; on several ranks also
migration) through maps between old and new rows (``row_maps``), otherwise directly.
Both are meant to change the cost of a rebuild only: the pair list is in the global
order at every build whatever the rows, and both ways of carrying a history copy the
same value. A serial run must therefore be bitwise the same whether it sorts at every
build (always through the maps), never after the first (never), or every few builds
(both)."""
import numpy as np
import pytest

import mpigran.engine as engine_mod
from mpigran.domain import self_world
from mpigran.simulation import Simulation
from scenes import assert_same_run, sheared_layer


REAL_CARRY = engine_mod.carry_pair_history
REAL_MAPS = engine_mod.row_maps


def run(tmp_path, label, sort_every, monkeypatch, calls):
    monkeypatch.setattr(engine_mod, "SORT_EVERY", sort_every)
    real_carry, real_maps = REAL_CARRY, REAL_MAPS

    def carry(*a):
        calls[label]["carry"] += 1
        return real_carry(*a)

    def maps(*a):
        calls[label]["maps"] += 1
        return real_maps(*a)

    monkeypatch.setattr(engine_mod, "carry_pair_history", carry)
    monkeypatch.setattr(engine_mod, "row_maps", maps)
    calls[label] = {"carry": 0, "maps": 0}
    sim = Simulation(sheared_layer("shear_cvbc", steps=1500), tmp_path / label,
                     world=self_world(), progress=False)
    sim.run()
    calls[label]["rebuilds"] = sim.engine.rebuilds
    sim.close()
    return tmp_path / label


def test_sort_schedule_and_history_carry_change_no_bit(tmp_path, monkeypatch):
    calls = {}
    every = run(tmp_path, "every", 1, monkeypatch, calls)
    never = run(tmp_path, "never", 10 ** 9, monkeypatch, calls)
    some = run(tmp_path, "some", 3, monkeypatch, calls)
    # not vacuous: many rebuilds, each way of carrying histories taken where expected
    assert calls["every"]["rebuilds"] > 20
    assert calls["every"]["maps"] == calls["every"]["carry"] > 20
    assert calls["never"]["carry"] > 20 and calls["never"]["maps"] == 0
    assert calls["some"]["maps"] > 5 and calls["some"]["carry"] - calls["some"]["maps"] > 10
    assert_same_run(every, never, "sorted at every build vs never")
    assert_same_run(every, some, "sorted at every build vs every third")
