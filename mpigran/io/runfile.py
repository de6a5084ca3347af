"""run.h5 (SPEC section 5): the writer rank 0 appends to, and the read-only view
``open_run`` gives notebooks."""

from __future__ import annotations

import json
import os
from functools import cached_property
from pathlib import Path

import numpy as np

from .errors import InputError
from .live import ENDED, SERIES, read_live_series, read_status, verdict
from .h5 import h5py, _read_arrays, _read_attrs, _replace_group


def _snapshot_name(step):
    step = int(step)
    if step < 0:
        raise ValueError(f"snapshot step must be >= 0, got {step}")
    return f"{step:010d}"


def ranks_by_attempt(attrs) -> list:
    """Every attempt's rank count from a run file's root attributes (a file written
    before the key: its one ``ranks``)."""
    if "ranks_by_attempt" in attrs:
        return [int(r) for r in json.loads(attrs["ranks_by_attempt"])]
    return [int(attrs.get("ranks", 1))]


class RunFile:
    """Writer of run.h5 (SPEC section 5).

    Series rows are buffered in memory and written in blocks, because resizing every
    series dataset once per row costs more than the row itself. Call ``flush()`` right
    before writing a checkpoint so that the row count recorded in the checkpoint is the
    row count on disk.
    """

    _CHUNK = 1024
    _BUFFER_ROWS = 256

    def __init__(self, h5file, path):
        self._f = h5file
        self.path = str(path)
        self._keys = None        # ordered series names, fixed by the first row
        self._dtypes = {}
        self._rows_on_disk = 0
        self._buffer = []
        if "series" in self._f:
            series = self._f["series"]
            names = list(series.keys())
            if names:
                lengths = {series[k].shape[0] for k in names}
                if len(lengths) != 1:
                    raise InputError(self.path, "series datasets have different lengths")
                self._keys = names
                self._dtypes = {k: series[k].dtype for k in names}
                self._rows_on_disk = lengths.pop()

    @classmethod
    def create(cls, path, scene_text: str, ranks: int, version: str) -> "RunFile":
        """Create (overwrite) a run file with its root attributes."""
        f = h5py.File(path, "w")
        f.attrs["mpigran_version"] = str(version)
        f.attrs["scene"] = str(scene_text)
        f.attrs["ranks"] = int(ranks)
        # every attempt's rank count (a restart appends its own: ``add_attempt``)
        f.attrs["ranks_by_attempt"] = json.dumps([int(ranks)])
        f.create_group("series")
        return cls(f, path)

    def add_attempt(self, ranks: int) -> None:
        """A restart's rank count, after those of the attempts before it (``ranks``
        stays the first attempt's)."""
        a = self._f.attrs
        a["ranks_by_attempt"] = json.dumps(ranks_by_attempt(a) + [int(ranks)])

    @classmethod
    def open_append(cls, path) -> "RunFile":
        """Reopen an existing run file for a restart; then ``truncate_series``."""
        path = str(path)
        if not os.path.isfile(path):
            raise InputError(path, "no such file")
        try:
            f = h5py.File(path, "r+")
        except OSError as e:
            raise InputError(path, f"cannot open as HDF5 run file ({e})") from None
        if "mpigran_version" not in f.attrs:
            f.close()
            raise InputError(path, "not an mpigran run file (no mpigran_version attribute)")
        f.require_group("series")
        return cls(f, path)

    # -- series

    @property
    def n_rows(self) -> int:
        """Rows appended so far, written or still buffered."""
        return self._rows_on_disk + len(self._buffer)

    @property
    def series_names(self):
        return list(self._keys) if self._keys is not None else []

    def append_series(self, row: dict) -> None:
        """Append one output row; every row must carry the same names as the first."""
        if self._keys is None:
            if not row:
                raise ValueError("series row is empty")
            self._keys = list(row.keys())
            for k, v in row.items():
                kind = np.asarray(v).dtype.kind
                if kind in "iu":
                    self._dtypes[k] = np.dtype(np.int64)
                elif kind == "b":
                    self._dtypes[k] = np.dtype(np.bool_)
                elif kind == "f":
                    self._dtypes[k] = np.dtype(np.float64)
                else:
                    raise ValueError(f"series '{k}': unsupported value {v!r}")
        elif set(row.keys()) != set(self._keys):
            missing = sorted(set(self._keys) - set(row))
            extra = sorted(set(row) - set(self._keys))
            raise ValueError(f"series row keys differ from the first row's: "
                             f"missing {missing}, unexpected {extra}")
        values = []
        for k in self._keys:
            v = row[k]
            kind = np.asarray(v).dtype.kind
            want = self._dtypes[k].kind
            if np.ndim(v) != 0 or kind not in "biuf" or (want in "ib" and kind == "f") \
                    or (want == "b" and kind != "b"):
                raise ValueError(f"series '{k}': value {v!r} does not fit a "
                                 f"{self._dtypes[k]} column")
            values.append(v)
        self._buffer.append(values)
        if len(self._buffer) >= self._BUFFER_ROWS:
            self._write_buffer()

    def series_arrays(self, n_rows=None) -> dict:
        """The first ``n_rows`` rows (all, by default) of every series, written or
        buffered."""
        self._write_buffer()
        series = self._f["series"]
        return {k: series[k][:n_rows] for k in self.series_names}

    def _write_buffer(self):
        if not self._buffer:
            return
        series = self._f["series"]
        n0, m = self._rows_on_disk, len(self._buffer)
        columns = list(zip(*self._buffer))
        for k, col in zip(self._keys, columns):
            if k not in series:
                series.create_dataset(k, shape=(0,), maxshape=(None,), dtype=self._dtypes[k],
                                      chunks=(self._CHUNK,))
            ds = series[k]
            ds.resize((n0 + m,))
            ds[n0:] = np.asarray(col, dtype=self._dtypes[k])
        self._rows_on_disk += m
        self._buffer = []

    def truncate_series(self, n_rows: int) -> None:
        """Keep the first n_rows rows (restart: the rows up to the checkpoint)."""
        n_rows = int(n_rows)
        self._write_buffer()
        if n_rows < 0:
            raise ValueError(f"n_rows must be >= 0, got {n_rows}")
        if n_rows > self._rows_on_disk:
            raise InputError(self.path, f"has {self._rows_on_disk} series rows, "
                                        f"the checkpoint expects {n_rows}")
        for k in self.series_names:
            self._f["series"][k].resize((n_rows,))
        self._rows_on_disk = n_rows

    # -- state groups

    def write_snapshot(self, step: int, arrays: dict, attrs: dict | None = None) -> None:
        """Write /snapshots/<step, 10 digits>/ (replaced if a restart rewrites it)."""
        snaps = self._f.require_group("snapshots")
        _replace_group(snaps, _snapshot_name(step), arrays, attrs)

    def truncate_snapshots(self, last_step: int) -> None:
        """Drop snapshots after last_step (restart from a checkpoint at last_step)."""
        if "snapshots" not in self._f:
            return
        snaps = self._f["snapshots"]
        for name in list(snaps.keys()):
            if int(name) > int(last_step):
                del snaps[name]

    def write_final(self, arrays: dict, attrs: dict | None = None) -> None:
        _replace_group(self._f, "final", arrays, attrs)

    def write_walls(self, arrays: dict, attrs: dict | None = None) -> None:
        _replace_group(self._f, "walls", arrays, attrs)

    def write_results(self, index: int, stage_type: str, attrs: dict) -> None:
        """/results/<index>_<stage_type> holding the stage's results as attributes."""
        results = self._f.require_group("results")
        _replace_group(results, f"{int(index)}_{stage_type}", {}, attrs)

    def read_results(self, before=None) -> dict:
        """The /results groups written so far (those of stages with index < ``before``),
        name -> attrs, in stage order: what a restart reports as done."""
        if "results" not in self._f:
            return {}
        names = sorted(self._f["results"].keys(), key=_result_order)
        return {n: _read_attrs(self._f["results"][n]) for n in names
                if before is None or _result_order(n)[0] < before}

    # -- lifecycle

    def flush(self) -> None:
        self._write_buffer()
        self._f.flush()

    def close(self) -> None:
        if self._f.id.valid:
            self.flush()
            self._f.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()
        return False


def _result_order(name):
    head = name.split("_")[0]
    return (int(head) if head.isdigit() else 1 << 62, name)


class Run:
    """Read-only view of a run.h5 for notebooks.

    Small things (attrs, series, results, the snapshot list) are read at open; /final,
    /walls and snapshots are read on first use. The file is never left open, so a
    notebook does not hold a lock on a run directory.
    """

    status = None      # status.json of the run, where it has one
    state = "finished"

    def __init__(self, path):
        self.path = str(path)
        with self._open() as f:
            self.attrs = _read_attrs(f)
            self.series = _read_arrays(f["series"]) if "series" in f else {}
            self.results = {}
            if "results" in f:
                names = sorted(f["results"].keys(), key=_result_order)
                self.results = {n: _read_attrs(f["results"][n]) for n in names}
            self.snapshots = sorted(int(s) for s in f["snapshots"].keys()) \
                if "snapshots" in f else []

    def _open(self):
        try:
            return h5py.File(self.path, "r")
        except OSError as e:
            raise InputError(self.path, f"cannot open run file ({e})") from None

    def _group(self, name):
        with self._open() as f:
            if name not in f:
                return {}
            return _read_arrays(f[name])

    @property
    def scene_text(self) -> str:
        return self.attrs.get("scene", "")

    @cached_property
    def final(self) -> dict:
        return self._group("final")

    @cached_property
    def walls(self) -> dict:
        return self._group("walls")

    def snapshot(self, step: int) -> dict:
        if int(step) not in self.snapshots:
            raise KeyError(f"{self.path}: no snapshot at step {step}")
        return self._group(f"snapshots/{_snapshot_name(step)}")

    def __repr__(self):
        n = len(next(iter(self.series.values()))) if self.series else 0
        return (f"Run({self.path!r}, {n} series rows, {len(self.snapshots)} snapshots, "
                f"{len(self.results)} results)")


class ResultsRun(Run):
    """A run seen through its results alone (a live run, a ledger point): no /final,
    /walls or snapshots to read."""

    snapshots = []

    @cached_property
    def final(self) -> dict:
        return {}

    @cached_property
    def walls(self) -> dict:
        return {}

    def snapshot(self, step):
        raise KeyError(f"{self.path}: no snapshots here ({type(self).__name__})")


class LiveRun(ResultsRun):
    """A run still running (or one that died running): the series from series.live up
    to its last complete row, the results of the stages done so far and the progress
    from status.json; run.h5 itself is not touched (its writer holds it). Snapshots and
    /final come with the finished file."""

    def __init__(self, path, status):
        self.path = str(path)
        self.status = status
        out_dir = os.path.dirname(self.path)
        try:
            with open(os.path.join(out_dir, "scene.toml")) as f:
                scene = f.read()
        except OSError:
            scene = ""
        self.attrs = {"mpigran_version": status.get("version", ""), "scene": scene,
                      "ranks": int(status.get("ranks", 1))}
        got = read_live_series(os.path.join(out_dir, SERIES))
        self.series = got[0] if got is not None else {}
        self.results = {k: dict(v) for k, v in sorted(status.get("results", {}).items(),
                                                         key=lambda kv: _result_order(kv[0]))}

    @property
    def state(self) -> str:
        return verdict(self.status)

    def __repr__(self):
        return f"Live{super().__repr__()[:-1]}, {self.state})"


def open_run(dir_or_file) -> Run:
    """Open DIR/run.h5 (or the given .h5 file) for reading. A run that has not ended
    (its status.json says running: live, or dead without closing its file) is read from
    its live files (``LiveRun``); an ended one from run.h5, with ``.status``."""
    p = Path(dir_or_file)
    if p.is_dir():
        p = p / "run.h5"
    status = read_status(p.parent)
    if status is not None and status.get("state") not in ENDED:
        return LiveRun(p, status)
    if not p.is_file():
        raise InputError(p, "no such run file")
    run = Run(p)
    run.status = status
    if status is not None:
        run.state = status["state"]
    return run
