"""The storage order of the grains and the way histories cross a rebuild decide no bit.

Grains are re-sorted into the global order only every ``engine.SORT_EVERY`` builds, and
between sorts a one-rank rebuild carries the shear histories by merging the old pair
list into the new one instead of through the hash table. Both are meant to change the
cost of a rebuild only: the pair list is in the global order at every build whatever
the rows, and both ways of carrying a history copy the same value. A serial run must
therefore be bitwise the same whether it sorts at every build (always the hash table),
never after the first (always the merge), or every few builds (both)."""
import numpy as np
import pytest

import mpigran.engine as engine_mod
from mpigran.domain import self_world
from mpigran.simulation import Simulation
from scenes import assert_same_run, sheared_layer


REAL_CARRY = engine_mod.carry_pair_history
REAL_TABLE = engine_mod.history_table


def run(tmp_path, label, sort_every, monkeypatch, calls):
    monkeypatch.setattr(engine_mod, "SORT_EVERY", sort_every)
    real_carry, real_table = REAL_CARRY, REAL_TABLE

    def carry(*a):
        calls[label]["merge"] += 1
        return real_carry(*a)

    def table(*a):
        calls[label]["table"] += 1
        return real_table(*a)

    monkeypatch.setattr(engine_mod, "carry_pair_history", carry)
    monkeypatch.setattr(engine_mod, "history_table", table)
    calls[label] = {"merge": 0, "table": 0}
    sim = Simulation(sheared_layer("shear_cvbc", steps=1500), tmp_path / label,
                     world=self_world(), progress=False)
    sim.run()
    calls[label]["rebuilds"] = sim.engine.rebuilds
    sim.close()
    return tmp_path / label


def test_sort_schedule_and_history_merge_change_no_bit(tmp_path, monkeypatch):
    calls = {}
    every = run(tmp_path, "every", 1, monkeypatch, calls)
    never = run(tmp_path, "never", 10 ** 9, monkeypatch, calls)
    some = run(tmp_path, "some", 3, monkeypatch, calls)
    # not vacuous: many rebuilds, each way of carrying histories taken where expected
    assert calls["every"]["rebuilds"] > 20
    assert calls["every"]["merge"] == 0 and calls["every"]["table"] > 20
    assert calls["never"]["merge"] > 20
    assert calls["some"]["merge"] > 10 and calls["some"]["table"] > 5
    assert_same_run(every, never, "sorted at every build vs never")
    assert_same_run(every, some, "sorted at every build vs every third")
