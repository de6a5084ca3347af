"""The results ledger (SPEC §8): a finished point's record, its protocol string, the
skip rule, the report's view of a point, and a rerun that reproduces it bit for bit."""
import json
import math

import pytest

from mpigran import ledger
from mpigran.cli import main as cli_main
from mpigran.protocols import STAGES

from scenes import compacted_layer


def _static(name="ledger_pt"):
    return compacted_layer(name, 0.86, n_side=8, seed=4, stages="""
[[stages]]
type = "relax"
[[stages]]
type = "step_strain"
""")


def test_every_stage_type_has_a_rule_version():
    assert set(ledger.RULES) == set(STAGES)
    text = _static().to_toml()
    assert ledger.protocol(text) == (f"compact.{ledger.RULES['compact']}+relax."
                                     f"{ledger.RULES['relax']}+step_strain."
                                     f"{ledger.RULES['step_strain']}")


def test_record_matches_and_reruns_bitwise(tmp_path, monkeypatch, capsys):
    import mpigran
    run = mpigran.run(_static(), tmp_path / "run")
    rec = ledger.record(tmp_path / "run", "unit")
    for key in ("name", "scene", "scene_hash", "protocol", "seed", "n_side", "mu", "nu", "bands",
                "ranks", "version", "commit", "cpu", "libraries", "wall_s", "steps",
                "results"):
        assert key in rec, key
    assert rec["nu"] == 0.86 and rec["seed"] == 4 and rec["ranks"] == 1
    assert {"numpy", "numba", "mpi4py", "MPI"} <= set(rec["libraries"])
    assert set(rec["results"]) == set(run.results)
    path = tmp_path / "docs" / "data" / "unit" / "pt.json"
    ledger.write_point(path, rec)
    json.loads(path.read_text())                  # plain JSON (no NaN tokens)
    back = ledger.read_point(path)
    assert not ledger.compare_results(back["results"], {k: dict(v) for k, v in
                                                        run.results.items()})
    text = run.scene_text
    assert ledger.matches(path, text)
    assert not ledger.matches(path, text.replace("0.86", "0.87"))
    # a rule change makes the point stale
    monkeypatch.setitem(ledger.RULES, "step_strain", ledger.RULES["step_strain"] + 1)
    assert not ledger.matches(path, text)
    monkeypatch.undo()
    # the report's view of a point
    view = ledger.LedgerRun(path)
    assert view.results["2_step_strain"]["G"] == run.results["2_step_strain"]["G"]
    assert view.scene_text == text and view.series == {} and view.final == {}
    # rerun from the file: identical results, exit 0
    assert cli_main(["rerun", str(path), "--out", str(tmp_path / "again"), "--quiet"]) == 0
    assert "identical" in capsys.readouterr().out
    # a changed result is caught
    rec["results"]["2_step_strain"]["G"] = math.nextafter(
        rec["results"]["2_step_strain"]["G"], 1.0)
    ledger.write_point(path, rec)
    assert cli_main(["rerun", str(path), "--out", str(tmp_path / "again2"),
                     "--quiet"]) == 1
    assert "2_step_strain.G" in capsys.readouterr().out


def test_nan_results_round_trip(tmp_path):
    rec = {"format": ledger.FORMAT, "scene": "", "results": {"0_x": {"a": float("nan"),
                                                                      "b": 1.5}}}
    ledger.write_point(tmp_path / "p.json", {**rec, "results": {"0_x": {
        "a": ledger._plain(float("nan")), "b": 1.5}}})
    back = ledger.read_point(tmp_path / "p.json")
    assert math.isnan(back["results"]["0_x"]["a"]) and back["results"]["0_x"]["b"] == 1.5
    assert not ledger.compare_results(back["results"], rec["results"])


def test_not_a_ledger_file_is_a_one_line_error(tmp_path, capsys):
    bad = tmp_path / "x.json"
    bad.write_text("{}")
    assert cli_main(["rerun", str(bad)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "not a ledger point file" in err[0]
    with pytest.raises(Exception):
        ledger.LedgerRun(bad)


def test_band_fractions_add_up_to_the_layers():
    """The bands' areas add up to every disk's area (disks cut by a band edge counted
    in part on each side), and a disk wholly in one band counts only there."""
    import numpy as np
    rng = np.random.default_rng(1)
    n, length, h = 200, 20.0, 20.0
    r = rng.uniform(0.1, 0.9, n)
    y = rng.uniform(r, h - r)                  # inside the layer
    b = ledger.band_fractions(y, r, length, 0.0, h, width=2.0)
    total = (2.0 * b["bottom"] + (h - 4.0) * b["interior"] + 2.0 * b["top"]) * length
    assert abs(total - np.sum(np.pi * r * r)) < 1e-9 * total
    one = ledger.band_fractions([1.0], [0.5], 10.0, 0.0, 10.0, width=2.0)
    assert abs(one["bottom"] - np.pi * 0.25 / 20.0) < 1e-15
    assert one["interior"] == 0.0 and one["top"] == 0.0
