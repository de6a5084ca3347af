import gzip
import os
import shutil

import h5py
import numpy as np
import pytest

from mpigran import io
from mpigran.io import InputError

BENCH = "/work/shared/bench/c24.data.gz"


# --------------------------------------------------------------------------- LAMMPS data

SMALL = """\
small test file, written by hand
# a comment line in the header

4 atoms   # trailing comment
3 atom types
0 bonds

0.0 10.0 xlo xhi
-1.0 5.0 ylo yhi
-0.5 0.5 zlo zhi

Masses

1 1.0
2 1.0
3 1.0

PairIJ Coeffs # gran/hooke/history

1 1 2.0 3.0
1 2 2.0 3.0

Atoms # sphere

3 1 0.8 1.0 10.25 2.0 0.0 -1 0 0
1 1 1.0 1.0 0.5 1.5 0.0 0 0 0
4 2 1.0 1.0 -0.5 0.0 0.0 1 0 0
2 3 0.6 1.0 9.5 4.0 0.0 0 0 0

Velocities

2 0.2 0.3 0 0 0 -0.7
1 0.1 -0.1 0 0 0 0.5
4 0 0 0 0 0 0
3 1e-3 2e-3 0 0 0 3.0

Pair Coeffs

1 2.0
"""


def _write(tmp_path, text, name="in.data"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _error(path):
    with pytest.raises(InputError) as exc:
        io.read_lammps_data(path)
    msg = str(exc.value)
    assert "\n" not in msg and str(path) in msg
    return msg


def test_bench_data_file():
    d = io.read_lammps_data(BENCH)
    assert d["id"].dtype == np.int64 and d["type"].dtype == np.int64
    assert np.all(np.diff(d["id"]) > 0)
    types, counts = np.unique(d["type"], return_counts=True)
    assert types.tolist() == [1, 2, 3]
    assert counts[0] == 576 and counts[1] == counts[2] > 0
    free = d["type"] == 1
    # make_pack.py cuts its Gaussian radii below at 0.1 only; wall grains have diameter 1
    assert np.all(d["radius"][free] > 0.1) and np.all(d["radius"][free] < 1.5)
    assert np.all(d["radius"][~free] == 0.5)
    assert np.all((d["x"] >= d["xlo"]) & (d["x"] < d["xhi"]))
    assert d["ylo"] < d["y"].min() and d["y"].max() < d["yhi"]
    assert d["xlo"] == 0.0 and d["xhi"] == 26.19699704514508
    assert np.any(d["vx"] != 0) and np.any(d["omega"] != 0)


def test_gz_and_plain_agree(tmp_path):
    plain = tmp_path / "c24.data"
    with gzip.open(BENCH, "rb") as src, open(plain, "wb") as dst:
        shutil.copyfileobj(src, dst)
    a = io.read_lammps_data(BENCH)
    b = io.read_lammps_data(plain)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_small_file_with_velocities_and_skipped_sections(tmp_path):
    d = io.read_lammps_data(_write(tmp_path, SMALL))
    assert d["id"].tolist() == [1, 2, 3, 4]
    assert d["type"].tolist() == [1, 3, 1, 2]
    np.testing.assert_array_equal(d["radius"], [0.5, 0.3, 0.4, 0.5])
    # in-range x keeps its exact value; out-of-range x is wrapped into [0, 10)
    np.testing.assert_allclose(d["x"], [0.5, 9.5, 0.25, 9.5], rtol=0, atol=1e-12)
    assert d["x"][0] == 0.5 and d["x"][1] == 9.5
    np.testing.assert_array_equal(d["y"], [1.5, 4.0, 2.0, 0.0])
    np.testing.assert_array_equal(d["vx"], [0.1, 0.2, 1e-3, 0.0])
    np.testing.assert_array_equal(d["vy"], [-0.1, 0.3, 2e-3, 0.0])
    np.testing.assert_array_equal(d["omega"], [0.5, -0.7, 3.0, 0.0])
    assert (d["xlo"], d["xhi"], d["ylo"], d["yhi"]) == (0.0, 10.0, -1.0, 5.0)


def test_no_velocities_gives_zeros(tmp_path):
    text = SMALL.split("Velocities")[0]
    d = io.read_lammps_data(_write(tmp_path, text))
    for k in ("vx", "vy", "omega"):
        np.testing.assert_array_equal(d[k], np.zeros(4))


def test_x_just_below_xlo_wraps_inside(tmp_path):
    text = SMALL.replace("4 2 1.0 1.0 -0.5 0.0", "4 2 1.0 1.0 -1e-17 0.0")
    d = io.read_lammps_data(_write(tmp_path, text))
    assert 0.0 <= d["x"][3] < 10.0


def test_missing_file(tmp_path):
    assert "no such file" in _error(tmp_path / "nope.data")


def test_truncated_file(tmp_path):
    text = SMALL.split("Velocities")[0].rstrip().rsplit("\n", 1)[0] + "\n"
    assert "truncated" in _error(_write(tmp_path, text))


def test_truncated_gzip(tmp_path):
    raw = gzip.compress(SMALL.encode())
    p = tmp_path / "cut.data.gz"
    p.write_bytes(raw[: len(raw) // 2])
    _error(p)


def test_duplicate_ids(tmp_path):
    text = SMALL.replace("4 2 1.0 1.0 -0.5", "1 2 1.0 1.0 -0.5")
    assert "duplicate atom id 1" in _error(_write(tmp_path, text))


def test_unparsable_number(tmp_path):
    text = SMALL.replace("2 3 0.6 1.0 9.5 4.0", "2 3 0.6 1.0 9.5x 4.0")
    msg = _error(_write(tmp_path, text))
    assert "9.5x" in msg and "line 28" in msg


def test_fractional_id(tmp_path):
    text = SMALL.replace("2 3 0.6 1.0 9.5 4.0", "2.5 3 0.6 1.0 9.5 4.0")
    assert "2.5" in _error(_write(tmp_path, text))


def test_missing_atoms_section(tmp_path):
    text = SMALL.split("Atoms # sphere")[0]
    assert "no Atoms section" in _error(_write(tmp_path, text))


def test_non_sphere_style(tmp_path):
    text = SMALL.replace("Atoms # sphere", "Atoms # atomic")
    assert "atomic" in _error(_write(tmp_path, text))


def test_wrong_column_count(tmp_path):
    text = SMALL.replace("Atoms # sphere", "Atoms").replace(
        "1 1 1.0 1.0 0.5 1.5 0.0 0 0 0", "1 1 0.5 1.5 0.0")
    assert "columns" in _error(_write(tmp_path, text))


def test_velocity_ids_must_match(tmp_path):
    text = SMALL.replace("4 0 0 0 0 0 0", "7 0 0 0 0 0 0")
    assert "Velocities" in _error(_write(tmp_path, text))


def test_bad_type_and_header(tmp_path):
    assert "atom type 4" in _error(_write(tmp_path, SMALL.replace(
        "2 3 0.6 1.0", "2 4 0.6 1.0")))
    assert "atoms" in _error(_write(tmp_path, SMALL.replace("4 atoms", "")))


# --------------------------------------------------------------------------- run.h5

def _row(i):
    return {"step": i * 100, "time": i * 0.1, "nu": 0.8 + i * 1e-3, "Z": 3.0}


def test_runfile_series_append_truncate_reopen(tmp_path):
    path = tmp_path / "run.h5"
    with io.RunFile.create(path, "name = 'x'\n", ranks=2, version="0.1") as rf:
        for i in range(300):  # more than one buffer block
            rf.append_series(_row(i))
        with pytest.raises(ValueError):
            rf.append_series({"step": 1, "time": 0.0})
        with pytest.raises(ValueError):
            rf.append_series({**_row(0), "step": 1.5})
        assert rf.n_rows == 300
        rf.write_snapshot(100, {"id": np.arange(3), "x": np.zeros(3)})
        rf.write_snapshot(200, {"id": np.arange(3), "x": np.ones(3)})
        rf.write_final({"id": np.arange(2)})
        rf.write_final({"id": np.arange(3), "x": np.ones(3)})
        rf.write_walls({"y": np.array([0.0, 20.0]), "vx": np.array([0.0, 1e-3])})
        rf.write_results(0, "compact", {"converged": True, "steps": 5})
        rf.write_results(1, "relax", {"G": 0.0})
        rf.write_results(1, "relax", {"G": 1.5, "Z_mean": 3.1, "converged": False})

    run = io.open_run(tmp_path)
    assert run.attrs["ranks"] == 2 and run.attrs["mpigran_version"] == "0.1"
    assert run.scene_text == "name = 'x'\n"
    assert run.series["step"].dtype == np.int64
    np.testing.assert_array_equal(run.series["step"], np.arange(300) * 100)
    np.testing.assert_array_equal(run.series["nu"], [_row(i)["nu"] for i in range(300)])
    assert run.snapshots == [100, 200]
    np.testing.assert_array_equal(run.snapshot(200)["x"], np.ones(3))
    with pytest.raises(KeyError):
        run.snapshot(300)
    assert sorted(run.final) == ["id", "x"]
    np.testing.assert_array_equal(run.walls["y"], [0.0, 20.0])
    assert list(run.results) == ["0_compact", "1_relax"]
    assert run.results["1_relax"] == {"G": 1.5, "Z_mean": 3.1, "converged": False}
    assert run.results["0_compact"]["converged"] is True
    with h5py.File(path, "r") as f:
        assert "0000000100" in f["snapshots"]

    # restart from a checkpoint taken after row 120 at step 12000
    with io.RunFile.open_append(path) as rf:
        assert rf.n_rows == 300
        rf.truncate_series(120)
        rf.truncate_snapshots(12000)
        with pytest.raises(ValueError):
            rf.append_series({"step": 1})
        for i in range(120, 130):
            rf.append_series(_row(i))
        with pytest.raises(InputError):
            rf.truncate_series(500)
    run = io.open_run(path)
    np.testing.assert_array_equal(run.series["step"], np.arange(130) * 100)
    assert all(len(v) == 130 for v in run.series.values())
    assert run.snapshots == [100, 200]


def test_open_append_errors(tmp_path):
    with pytest.raises(InputError):
        io.RunFile.open_append(tmp_path / "missing.h5")
    junk = tmp_path / "junk.h5"
    junk.write_bytes(b"not hdf5")
    with pytest.raises(InputError):
        io.RunFile.open_append(junk)
    with pytest.raises(InputError):
        io.open_run(tmp_path / "nothing")


# --------------------------------------------------------------------------- checkpoints

def _state(seed):
    rng = np.random.default_rng(seed)
    arrays = {
        "grains": rng.standard_normal((18, 50)),
        "id": np.arange(50, dtype=np.int64),
        "history": {"i": rng.integers(0, 50, 30), "s": rng.standard_normal(30)},
    }
    attrs = {"step": 12345, "time": 1.2345678901234567, "stage": "shear_cvbc",
             "converged": True, "rng": str(rng.bit_generator.state),
             "wall_y": np.array([0.0, 25.5])}
    return arrays, attrs


def _assert_same(a, b):
    assert a.keys() == b.keys()
    for k in a:
        if isinstance(a[k], dict):
            _assert_same(a[k], b[k])
        else:
            assert np.asarray(a[k]).dtype == np.asarray(b[k]).dtype
            np.testing.assert_array_equal(a[k], b[k])


def test_checkpoint_round_trip_is_bitwise(tmp_path):
    path = str(tmp_path / "checkpoint.h5")
    arrays, attrs = _state(1)
    io.write_checkpoint(path, arrays, attrs)
    back, battrs = io.read_checkpoint(path)
    _assert_same(arrays, back)
    assert battrs.keys() == attrs.keys()
    assert battrs["step"] == 12345 and isinstance(battrs["step"], int)
    assert battrs["time"] == attrs["time"] and battrs["converged"] is True
    assert battrs["stage"] == "shear_cvbc" and battrs["rng"] == attrs["rng"]
    np.testing.assert_array_equal(battrs["wall_y"], attrs["wall_y"])
    assert not os.path.exists(path + ".tmp")


def test_failed_checkpoint_write_keeps_old_one(tmp_path, monkeypatch):
    path = str(tmp_path / "checkpoint.h5")
    old_arrays, old_attrs = _state(1)
    io.write_checkpoint(path, old_arrays, old_attrs)
    new_arrays, new_attrs = _state(2)

    from mpigran.io import checkpoint as ckio
    real = ckio._write_arrays

    def crash_midway(group, arrays):
        real(group, {"grains": arrays["grains"]})
        raise RuntimeError("simulated crash")

    monkeypatch.setattr(ckio, "_write_arrays", crash_midway)
    with pytest.raises(RuntimeError):
        io.write_checkpoint(path, new_arrays, new_attrs)
    monkeypatch.undo()

    def crash_replace(src, dst):
        raise OSError("simulated crash before rename")

    monkeypatch.setattr(ckio.os, "replace", crash_replace)
    with pytest.raises(OSError):
        io.write_checkpoint(path, new_arrays, new_attrs)
    monkeypatch.undo()

    back, battrs = io.read_checkpoint(path)
    _assert_same(old_arrays, back)
    assert battrs["rng"] == old_attrs["rng"]
    assert not os.path.exists(path + ".tmp")

    # a stale tmp from a real crash neither blocks nor leaks into the next write
    with open(path + ".tmp", "wb") as f:
        f.write(b"half a file")
    io.write_checkpoint(path, new_arrays, new_attrs)
    _assert_same(new_arrays, io.read_checkpoint(path)[0])


def test_corrupt_checkpoints(tmp_path):
    good = str(tmp_path / "good.h5")
    io.write_checkpoint(good, *_state(3))
    raw = open(good, "rb").read()
    cases = {"garbage.h5": b"\x00garbage" * 100, "empty.h5": b"",
             "half.h5": raw[: len(raw) // 2]}
    for name, content in cases.items():
        p = tmp_path / name
        p.write_bytes(content)
        with pytest.raises(InputError) as exc:
            io.read_checkpoint(p)
        assert str(p) in str(exc.value) and "\n" not in str(exc.value)
    other = tmp_path / "run.h5"
    io.RunFile.create(other, "", 1, "0").close()
    with pytest.raises(InputError, match="not a complete mpigran checkpoint"):
        io.read_checkpoint(other)
    with pytest.raises(InputError, match="no such"):
        io.read_checkpoint(tmp_path / "missing.h5")


def test_checkpoint_rejects_unstorable_attrs(tmp_path):
    with pytest.raises(TypeError, match="int64"):
        io.write_checkpoint(str(tmp_path / "c.h5"), {}, {"state": 2**100})
    assert not os.listdir(tmp_path)


# --------------------------------------------------------------------------- export

def _frames():
    rng = np.random.default_rng(0)
    for step in (0, 500):
        n = 5
        yield (step, 10.0, -1.0, 12.0, {
            "id": np.arange(1, n + 1), "x": rng.uniform(0, 10, n), "y": rng.uniform(0, 11, n),
            "vx": rng.standard_normal(n), "vy": rng.standard_normal(n),
            "radius": rng.uniform(0.1, 0.9, n), "omega": rng.standard_normal(n)})


def test_write_xyz(tmp_path):
    path = tmp_path / "out.xyz"
    assert io.write_xyz(path, _frames()) == 2
    lines = path.read_text().splitlines()
    expected = list(_frames())
    pos = 0
    for step, lx, ylo, yhi, a in expected:
        n = int(lines[pos])
        assert n == 5
        comment = lines[pos + 1]
        assert "Properties=id:I:1:pos:R:3:velo:R:3:radius:R:1" in comment
        assert 'Lattice="10.0 0 0 0 13.0 0 0 0 1.0"' in comment
        assert f"Timestep={step}" in comment
        table = np.array([l.split() for l in lines[pos + 2: pos + 2 + n]], dtype=float)
        np.testing.assert_array_equal(table[:, 0], a["id"])
        np.testing.assert_array_equal(table[:, 1], a["x"])
        np.testing.assert_array_equal(table[:, 2], a["y"])
        np.testing.assert_array_equal(table[:, 3], 0.0)
        np.testing.assert_array_equal(table[:, 4], a["vx"])
        np.testing.assert_array_equal(table[:, 7], a["radius"])
        np.testing.assert_array_equal(table[:, 8], a["omega"])
        pos += 2 + n
    assert pos == len(lines)


def test_write_lammps_dump(tmp_path):
    path = tmp_path / "out.dump"
    frames = list(_frames())
    del frames[0][4]["omega"], frames[1][4]["omega"]
    assert io.write_lammps_dump(path, frames) == 2
    lines = path.read_text().splitlines()
    pos = 0
    for step, lx, ylo, yhi, a in frames:
        assert lines[pos] == "ITEM: TIMESTEP" and int(lines[pos + 1]) == step
        assert lines[pos + 2] == "ITEM: NUMBER OF ATOMS"
        n = int(lines[pos + 3])
        assert lines[pos + 4] == "ITEM: BOX BOUNDS pp ff pp"
        assert [float(v) for v in lines[pos + 5].split()] == [0.0, lx]
        assert [float(v) for v in lines[pos + 6].split()] == [ylo, yhi]
        assert lines[pos + 8] == "ITEM: ATOMS id type x y z vx vy vz radius"
        table = np.array([l.split() for l in lines[pos + 9: pos + 9 + n]], dtype=float)
        assert table.shape == (5, 9)
        np.testing.assert_array_equal(table[:, 0], a["id"])
        np.testing.assert_array_equal(table[:, 1], 1)
        np.testing.assert_array_equal(table[:, 2], a["x"])
        np.testing.assert_array_equal(table[:, 6], a["vy"])
        pos += 9 + n
    assert pos == len(lines)


def test_export_missing_array(tmp_path):
    with pytest.raises(ValueError, match="radius"):
        io.write_xyz(tmp_path / "x.xyz", [(0, 1.0, 0.0, 1.0, {"id": [1], "x": [0.0],
                                                                "y": [0.0], "vx": [0.0],
                                                                "vy": [0.0]})])
