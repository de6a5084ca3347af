"""Files in and out: LAMMPS data, run.h5, checkpoints, OVITO exports.

This is the only module that imports h5py, so the on-disk layout (SPEC section 5) lives
here and nowhere else. Every writer here is meant to be called on one rank (rank 0);
gathering is the caller's business.
"""

from __future__ import annotations

import gzip
import json
import os
from functools import cached_property
from pathlib import Path

import h5py
import numpy as np

__all__ = [
    "InputError",
    "read_lammps_data",
    "RunFile",
    "Run",
    "open_run",
    "write_checkpoint",
    "read_checkpoint",
    "read_checkpoint_attrs",
    "write_xyz",
    "write_lammps_dump",
]


class InputError(ValueError):
    """A problem with a file the user gave us; the message is one line, path first."""

    def __init__(self, path, problem=None):
        # One argument (a ready message) keeps pickling and ad-hoc use working.
        self.path = str(path)
        self.problem = None if problem is None else " ".join(str(problem).split())
        super().__init__(self.path if problem is None else f"{self.path}: {self.problem}")


# --------------------------------------------------------------------------- LAMMPS data

_SPHERE_COLUMNS = "id type diameter density x y z [ix iy iz]"


def _open_text(path):
    # Sniff the gzip magic instead of trusting the suffix: renamed files are common.
    with open(path, "rb") as f:
        magic = f.read(2)
    if magic == b"\x1f\x8b":
        return gzip.open(path, "rt", encoding="utf-8")
    return open(path, "r", encoding="utf-8")


def _split_comment(line):
    body, _, comment = line.partition("#")
    return body.strip(), comment.strip()


def _parse_header(path, lineno, body, header):
    tok = body.split()
    try:
        if tok[-2:] in (["xlo", "xhi"], ["ylo", "yhi"], ["zlo", "zhi"]) and len(tok) == 4:
            header[tok[2]] = (float(tok[0]), float(tok[1]))
        elif tok[-3:] == ["xy", "xz", "yz"] and len(tok) == 6:
            if any(float(t) != 0.0 for t in tok[:3]):
                raise InputError(path, f"line {lineno}: triclinic box (tilt '{body}') "
                                       "is not supported")
        elif len(tok) == 2 and tok[1] == "atoms":
            header["atoms"] = int(tok[0])
        elif len(tok) == 3 and tok[1:] == ["atom", "types"]:
            header["atom types"] = int(tok[0])
        # other counts (bonds, ellipsoids, tilt factors, ...) do not matter in 2D sphere runs
    except ValueError:
        raise InputError(path, f"line {lineno}: cannot parse header line '{body}'") from None


def _parse_section(path, section, bodies, linenos, ncols_allowed, int_cols, what):
    """Data lines of a section -> float64 table (n, ncols); int_cols checked integral."""
    n = len(bodies)
    try:
        table = np.loadtxt(bodies, dtype=np.float64, ndmin=2, comments=None)
        ok = table.shape == (n, table.shape[1]) and table.shape[1] in ncols_allowed
        if ok:
            ints = table[:, int_cols]
            ok = bool(np.all((ints == np.rint(ints)) & (np.abs(ints) < 2.0**53)))
    except ValueError:
        ok = False
    if ok:
        return table
    # Slow path, only to name the offending line.
    allowed = " or ".join(str(c) for c in ncols_allowed)
    ncols = None
    for body, lineno in zip(bodies, linenos):
        tok = body.split()
        if len(tok) not in ncols_allowed:
            raise InputError(path, f"line {lineno}: {section} line has {len(tok)} columns, "
                                   f"expected {allowed} ({what})")
        if ncols is not None and len(tok) != ncols:
            raise InputError(path, f"line {lineno}: {section} lines have inconsistent "
                                   "column counts")
        ncols = len(tok)
        for c, t in enumerate(tok):
            try:
                v = float(t)
            except ValueError:
                v = None
            # same rule as the fast path: an integer column takes any integral number
            if v is None or (c in int_cols and not (abs(v) < 2.0**53 and v == np.rint(v))):
                kind = "integer" if c in int_cols else "number"
                raise InputError(path, f"line {lineno}: cannot parse {kind} '{t}' in "
                                       f"{section} section (column {c + 1})")
    raise InputError(path, f"cannot parse the {section} section")


def read_lammps_data(path) -> dict:
    """Read a 2D LAMMPS ``atom_style sphere`` data file (plain or gzipped).

    Returns arrays sorted by id: ``id, type`` (int64), ``radius, x, y, vx, vy, omega``
    (float64; ``omega`` is wz) and floats ``xlo, xhi, ylo, yhi``. x is wrapped into
    [xlo, xhi) because the box is periodic in x; image flags are ignored. Velocities
    default to zero when the file has no Velocities section.
    """
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(path, "no such file")
    header = {}
    sections = {}       # name -> (data lines, their line numbers); others stay empty
    atom_style = None
    current = None
    in_header = True
    try:
        with _open_text(path) as f:
            for lineno, line in enumerate(f, start=1):
                if lineno == 1:
                    continue  # LAMMPS always treats the first line as a title
                if "#" in line:
                    body, comment = _split_comment(line)
                else:
                    body, comment = line.strip(), ""
                if not body:
                    continue
                if body[0].isalpha():
                    in_header = False
                    current = " ".join(body.split())
                    if current in sections and current in ("Atoms", "Velocities"):
                        raise InputError(path, f"line {lineno}: second '{current}' section")
                    sections[current] = ([], [])
                    if current == "Atoms":
                        atom_style = comment.split()[0] if comment else None
                    continue
                if in_header:
                    _parse_header(path, lineno, body, header)
                elif current in ("Atoms", "Velocities"):
                    bodies, lines = sections[current]
                    bodies.append(body)
                    lines.append(lineno)
                # lines of any other section (Masses, Pair Coeffs, ...) are skipped
    except InputError:
        raise
    except UnicodeDecodeError:
        raise InputError(path, "not a text LAMMPS data file") from None
    except EOFError:
        raise InputError(path, "truncated gzip stream") from None
    except OSError as e:
        raise InputError(path, f"cannot read file ({e})") from None

    if "atoms" not in header:
        raise InputError(path, "header has no 'N atoms' line")
    n = header["atoms"]
    if n <= 0:
        raise InputError(path, f"header declares {n} atoms")
    for key in ("xlo", "ylo"):
        if key not in header:
            hi = "xhi" if key == "xlo" else "yhi"
            raise InputError(path, f"header has no '{key} {hi}' line")
    xlo, xhi = header["xlo"]
    ylo, yhi = header["ylo"]
    if not (np.isfinite([xlo, xhi, ylo, yhi]).all() and xhi > xlo and yhi > ylo):
        raise InputError(path, f"bad box bounds x [{xlo}, {xhi}], y [{ylo}, {yhi}]")
    if "Atoms" not in sections:
        raise InputError(path, "no Atoms section")
    if atom_style is not None and atom_style != "sphere":
        raise InputError(path, f"Atoms section is atom_style '{atom_style}', "
                               "expected 'sphere'")

    bodies, linenos = sections["Atoms"]
    if len(bodies) < n:
        raise InputError(path, f"truncated: Atoms section has {len(bodies)} lines, "
                               f"header declares {n} atoms")
    if len(bodies) > n:
        raise InputError(path, f"line {linenos[n]}: Atoms section has more lines than the "
                               f"{n} atoms the header declares")
    linenos = np.asarray(linenos, dtype=np.int64)
    table = _parse_section(path, "Atoms", bodies, linenos, (7, 10),
                           [0, 1] + ([7, 8, 9] if bodies and len(bodies[0].split()) == 10
                                     else []), _SPHERE_COLUMNS)
    ids = table[:, 0].astype(np.int64)
    types = table[:, 1].astype(np.int64)
    num = table[:, [2, 4, 5]]
    diameter, x, y = num[:, 0], num[:, 1], num[:, 2]

    uniq, counts = np.unique(ids, return_counts=True)
    if uniq.size != ids.size:
        dup = uniq[counts > 1][0]
        raise InputError(path, f"duplicate atom id {dup} in Atoms section")
    bad = ~np.isfinite(num).all(axis=1)
    if bad.any():
        raise InputError(path, f"line {linenos[bad][0]}: non-finite number in Atoms section")
    bad = diameter <= 0
    if bad.any():
        raise InputError(path, f"line {linenos[bad][0]}: atom {ids[bad][0]} has diameter "
                               f"{diameter[bad][0]}, expected > 0")
    ntypes = header.get("atom types")
    if ntypes is not None:
        bad = (types < 1) | (types > ntypes)
        if bad.any():
            raise InputError(path, f"line {linenos[bad][0]}: atom type {types[bad][0]} "
                                   f"outside 1..{ntypes}")

    order = np.argsort(ids, kind="stable")
    ids, types, diameter, x, y = ids[order], types[order], diameter[order], x[order], y[order]

    vx = np.zeros(n)
    vy = np.zeros(n)
    omega = np.zeros(n)
    if "Velocities" in sections:
        vbodies, vlines = sections["Velocities"]
        if len(vbodies) < n:
            raise InputError(path, f"truncated: Velocities section has {len(vbodies)} lines, "
                                   f"header declares {n} atoms")
        if len(vbodies) > n:
            raise InputError(path, f"line {vlines[n]}: Velocities section has more lines "
                                   f"than the {n} atoms the header declares")
        vlines = np.asarray(vlines, dtype=np.int64)
        vtable = _parse_section(path, "Velocities", vbodies, vlines, (7,), [0],
                                "id vx vy vz wx wy wz")
        vid = vtable[:, 0].astype(np.int64)
        vnum = vtable[:, [1, 2, 6]]
        vorder = np.argsort(vid, kind="stable")
        vid, vnum, vlines = vid[vorder], vnum[vorder], vlines[vorder]
        mismatch = vid != ids
        if mismatch.any():
            k = int(np.argmax(mismatch))
            dup = np.unique(vid).size != vid.size
            why = "duplicate" if dup else "unknown or missing"
            raise InputError(path, f"Velocities section has {why} atom ids "
                                   f"(first mismatch near id {vid[k]}, line {vlines[k]})")
        if not np.isfinite(vnum).all():
            raise InputError(path, "non-finite number in Velocities section")
        vx, vy, omega = vnum[:, 0].copy(), vnum[:, 1].copy(), vnum[:, 2].copy()

    # Only touch out-of-range x so that in-range coordinates keep their exact bits.
    length = xhi - xlo
    out = (x < xlo) | (x >= xhi)
    if out.any():
        xw = xlo + np.mod(x[out] - xlo, length)
        xw[xw >= xhi] = xlo  # mod of a tiny negative offset rounds up to exactly L
        x[out] = xw

    return {
        "id": ids, "type": types, "radius": diameter / 2.0,
        "x": x, "y": y, "vx": vx, "vy": vy, "omega": omega,
        "xlo": float(xlo), "xhi": float(xhi), "ylo": float(ylo), "yhi": float(yhi),
    }


# --------------------------------------------------------------------------- helpers

def _py(value):
    """HDF5 attribute -> plain Python value (numpy scalars and bytes leak otherwise)."""
    if isinstance(value, bytes):
        return value.decode("utf-8")
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray) and value.dtype.kind in "OSU":
        return [_py(v) for v in value.tolist()]
    return value


def _check_attr(name, value):
    if isinstance(value, (bool, np.bool_, str, float, np.floating, np.integer)):
        return value
    if isinstance(value, int):
        if not -2**63 <= value < 2**63:
            raise TypeError(f"attr '{name}': integer {value} does not fit in int64; "
                            "store it as a string")
        return value
    if isinstance(value, np.ndarray) and value.dtype.kind in "biuf":
        return value
    if isinstance(value, (list, tuple)):
        arr = np.asarray(value)
        if arr.dtype.kind in "biuf" and arr.ndim == 1:
            return arr
    raise TypeError(f"attr '{name}': unsupported type {type(value).__name__} "
                    "(use int, float, bool, str or a numeric array)")


def _set_attrs(obj, attrs):
    for k, v in attrs.items():
        obj.attrs[k] = _check_attr(k, v)


def _read_attrs(obj):
    return {k: _py(v) for k, v in obj.attrs.items()}


class Streamed:
    """Datasets written slice by slice: ``spec`` maps each name to (dtype, shape of a
    row), ``lengths`` lists, per piece, each dataset's rows in it, and ``pieces``
    yields the pieces (dicts of arrays) in order — on an MPI run rank 0 receives them
    from the other ranks one at a time (``rows.stream``). In an ``arrays`` dict its
    datasets go into the group that holds it, under their own names."""

    def __init__(self, spec, lengths, pieces):
        self.spec = spec
        self.lengths = lengths
        self.pieces = pieces

    def write_into(self, group):
        totals = {k: sum(ln[k] for ln in self.lengths) for k in self.spec}
        ds = {}
        for k, (dtype, inner) in self.spec.items():
            if np.dtype(dtype).kind not in "biuf":
                raise TypeError(f"array '{k}': unsupported dtype {dtype}")
            ds[k] = group.create_dataset(k, shape=(totals[k],) + tuple(inner), dtype=dtype)
        off = dict.fromkeys(self.spec, 0)
        for piece in self.pieces:
            for k in self.spec:
                a = np.asarray(piece[k])
                if a.shape[0]:
                    ds[k][off[k]:off[k] + a.shape[0]] = a
                off[k] += a.shape[0]
        for k in self.spec:
            if off[k] != totals[k]:
                raise ValueError(f"array '{k}': {off[k]} rows streamed, {totals[k]} announced")


def _write_arrays(group, arrays):
    for name, value in arrays.items():
        if isinstance(value, Streamed):
            value.write_into(group)
        elif isinstance(value, dict):
            _write_arrays(group.create_group(name), value)
        else:
            arr = np.asarray(value)
            if arr.dtype.kind not in "biuf":
                raise TypeError(f"array '{name}': unsupported dtype {arr.dtype}")
            group.create_dataset(name, data=arr)


def _read_arrays(group):
    out = {}
    for name, item in group.items():
        if isinstance(item, h5py.Group):
            out[name] = _read_arrays(item)
        else:
            out[name] = item[()]
    return out


def _replace_group(parent, name, arrays, attrs=None):
    if name in parent:
        del parent[name]
    g = parent.create_group(name)
    _write_arrays(g, arrays)
    if attrs:
        _set_attrs(g, attrs)
    return g


def _snapshot_name(step):
    step = int(step)
    if step < 0:
        raise ValueError(f"snapshot step must be >= 0, got {step}")
    return f"{step:010d}"


# --------------------------------------------------------------------------- run.h5 writer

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
        f.create_group("series")
        return cls(f, path)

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


# --------------------------------------------------------------------------- run.h5 reader

def _result_order(name):
    head = name.split("_")[0]
    return (int(head) if head.isdigit() else 1 << 62, name)


class Run:
    """Read-only view of a run.h5 for notebooks.

    Small things (attrs, series, results, the snapshot list) are read at open; /final,
    /walls and snapshots are read on first use. The file is never left open, so a
    notebook does not hold a lock on a run directory.
    """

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


def open_run(dir_or_file) -> Run:
    """Open DIR/run.h5 (or the given .h5 file) for reading."""
    p = Path(dir_or_file)
    if p.is_dir():
        p = p / "run.h5"
    if not p.is_file():
        raise InputError(p, "no such run file")
    return Run(p)


# --------------------------------------------------------------------------- checkpoints

_CHECKPOINT_MARK = "_mpigran_checkpoint_format"
_CHECKPOINT_FORMAT = 1


def write_checkpoint(path, arrays: dict, attrs: dict) -> None:
    """Write a checkpoint atomically: the previous file survives any crash mid-write.

    ``arrays`` maps names to numeric arrays or to dicts of them (stored as subgroups);
    ``attrs`` holds ints, floats, bools, strings or small numeric arrays. Values too
    big for int64 (e.g. a PCG64 state) must be passed as strings.
    """
    path = str(path)
    if _CHECKPOINT_MARK in attrs:
        raise ValueError(f"attr name '{_CHECKPOINT_MARK}' is reserved")
    tmp = path + ".tmp"
    try:
        with h5py.File(tmp, "w") as f:
            _write_arrays(f, arrays)
            _set_attrs(f, attrs)
            # Written last, so a file without it is known to be incomplete.
            f.attrs[_CHECKPOINT_MARK] = _CHECKPOINT_FORMAT
            f.flush()
            synced = _fsync_h5(f)
        if not synced:
            _fsync_path(tmp)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except OSError:
            pass
        raise
    # Make the rename itself durable.
    _fsync_path(os.path.dirname(os.path.abspath(path)), directory=True)


def _fsync_h5(f):
    try:
        fd = f.id.get_vfd_handle()
    except Exception:
        return False  # not the sec2 driver: fall back to reopening the file
    if not isinstance(fd, int):
        return False
    os.fsync(fd)
    return True


def _fsync_path(path, directory=False):
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    try:
        fd = os.open(path, flags)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:
        pass  # some filesystems refuse fsync on directories
    finally:
        os.close(fd)


_READ_BLOCK = 1 << 18


def _read_rows(group, names, keep):
    """The rows of datasets ``names`` of ``group`` for which ``keep(block)`` (a dict of
    the block's arrays -> bool mask) holds, read block by block: a rank takes its share
    of a checkpoint without holding the whole of it."""
    n = group[names[0]].shape[0]
    parts = {k: [] for k in names}
    for b0 in range(0, n, _READ_BLOCK):
        block = {k: group[k][b0:b0 + _READ_BLOCK] for k in names}
        m = keep(block)
        for k in names:
            parts[k].append(block[k][m])
    return {k: (np.concatenate(v) if v else group[k][:0]) for k, v in parts.items()}


def read_checkpoint_attrs(path):
    """The attributes of a complete checkpoint (what a restart decides its layout by)."""
    return _open_checkpoint(path, lambda f, attrs: attrs)


def read_checkpoint(path, owned=None):
    """Inverse of write_checkpoint -> (arrays, attrs). ``owned(ids, C) -> bool mask``:
    read only those grains and the history copies they own, block by block (a rank of
    a restart takes its share without holding the whole system)."""
    return _open_checkpoint(path, lambda f, attrs: (_checkpoint_arrays(f, owned), attrs))


def _open_checkpoint(path, read):
    path = str(path)
    if not os.path.isfile(path):
        raise InputError(path, "no such checkpoint file")
    try:
        with h5py.File(path, "r") as f:
            attrs = _read_attrs(f)
            if attrs.pop(_CHECKPOINT_MARK, None) != _CHECKPOINT_FORMAT:
                raise InputError(path, "not a complete mpigran checkpoint")
            return read(f, attrs)
    except InputError:
        raise
    except (OSError, KeyError, RuntimeError, ValueError, TypeError) as e:
        raise InputError(path, f"corrupt or unreadable checkpoint ({e})") from None


def _checkpoint_arrays(f, owned):
    if owned is None:
        return _read_arrays(f)
    arrays = {k: _read_arrays(v) if isinstance(v, h5py.Group) else v[()]
              for k, v in f.items() if k not in ("grains", "history")}
    g = _read_rows(f["grains"], ["ids", "G", "C", "F"], lambda b: owned(b["ids"], b["C"]))
    mine = np.sort(g["ids"])

    def own_copy(b):
        if mine.size == 0:
            return np.zeros(b["i"].size, bool)
        pos = np.minimum(np.searchsorted(mine, b["i"]), mine.size - 1)
        return mine[pos] == b["i"]

    arrays["grains"] = g
    arrays["history"] = _read_rows(f["history"], ["i", "j", "s"], own_copy)
    return arrays


# --------------------------------------------------------------------------- OVITO export

_FRAME_KEYS = ("id", "x", "y", "vx", "vy", "radius")


def _open_out(path):
    path = str(path)
    if path.endswith(".gz"):
        return gzip.open(path, "wt", encoding="utf-8")
    return open(path, "w", encoding="utf-8")


def _frame_arrays(step, arrays):
    missing = [k for k in _FRAME_KEYS if k not in arrays]
    if missing:
        raise ValueError(f"frame at step {step}: missing arrays {missing}")
    n = len(arrays["id"])
    keys = list(_FRAME_KEYS) + [k for k in ("type", "omega") if k in arrays]
    out = {k: np.asarray(arrays[k]) for k in keys}
    for k, v in out.items():
        if v.shape != (n,):
            raise ValueError(f"frame at step {step}: '{k}' has shape {v.shape}, expected ({n},)")
    return n, out


def write_xyz(path, frames) -> int:
    """Extended XYZ for OVITO; one frame per (step, l, ylo, yhi, arrays). Returns count.

    The box is [0, l) x [ylo, yhi], one unit thick in z, periodic in x only.
    """
    count = 0
    with _open_out(path) as f:
        for step, lx, ylo, yhi, arrays in frames:
            lx, ylo, yhi = float(lx), float(ylo), float(yhi)
            n, a = _frame_arrays(step, arrays)
            props = "id:I:1:pos:R:3:velo:R:3:radius:R:1"
            cols = [a["id"], a["x"], a["y"], np.zeros(n), a["vx"], a["vy"], np.zeros(n),
                    a["radius"]]
            fmt = ["%d"] + ["%.17g"] * 7
            if "omega" in a:
                props += ":omega:R:1"
                cols.append(a["omega"])
                fmt.append("%.17g")
            f.write(f"{n}\n")
            f.write(f'Lattice="{lx!r} 0 0 0 {yhi - ylo!r} 0 0 0 1.0" '
                    f'Origin="0 {ylo!r} -0.5" Properties={props} '
                    f'Timestep={int(step)} pbc="T F F"\n')
            if n:
                np.savetxt(f, np.column_stack(cols), fmt=fmt)
            count += 1
    return count


def write_lammps_dump(path, frames) -> int:
    """LAMMPS text dump (z = 0, omegaz when omega is given); returns the frame count."""
    count = 0
    with _open_out(path) as f:
        for step, lx, ylo, yhi, arrays in frames:
            lx, ylo, yhi = float(lx), float(ylo), float(yhi)
            n, a = _frame_arrays(step, arrays)
            types = a.get("type", np.ones(n, dtype=np.int64))
            cols = [a["id"], types, a["x"], a["y"], np.zeros(n), a["vx"], a["vy"],
                    np.zeros(n), a["radius"]]
            fmt = ["%d", "%d"] + ["%.17g"] * 7
            names = "id type x y z vx vy vz radius"
            if "omega" in a:
                names += " omegaz"
                cols.append(a["omega"])
                fmt.append("%.17g")
            f.write(f"ITEM: TIMESTEP\n{int(step)}\nITEM: NUMBER OF ATOMS\n{n}\n"
                    f"ITEM: BOX BOUNDS pp ff pp\n0 {lx!r}\n{ylo!r} {yhi!r}\n-0.5 0.5\n"
                    f"ITEM: ATOMS {names}\n")
            if n:
                np.savetxt(f, np.column_stack(cols), fmt=fmt)
            count += 1
    return count


DATA_TYPES = {"free_types": 1, "bottom_wall_types": 2, "top_wall_types": 3}


def lammps_data_init(path, soft_start=False) -> str:
    """The ``[init]`` table of a scene that starts from a file of ``write_lammps_data``."""
    lines = ["[init]", f"lammps_data = {json.dumps(str(path))}"]   # a TOML basic string
    lines += [f"{k} = [{t}]" for k, t in DATA_TYPES.items()]
    if soft_start:
        lines.append("soft_start = true")
    return "\n".join(lines) + "\n"


def write_lammps_data(path, free, walls, length, wall_diameter, masses, wall_mass=1.0,
                      title="mpigran state") -> int:
    """A LAMMPS ``atom_style sphere`` data file of one state, with a Velocities section:
    free grains type 1, bottom wall grains type 2, top wall grains type 3 (DATA_TYPES;
    ``lammps_data_init`` gives the ``[init]`` table that reads them back).

    ``free``: /final arrays (id, x, y, vx, vy, radius, optional omega); ``walls``: arrays
    id, x, y, vx, vy and side (0 bottom, 1 top) of the wall grains. The density column
    is mass / (pi r^2), the 2D rule of LAMMPS's read_data. The y bounds leave the top
    wall room to rise by a quarter of the gap. Returns the number of atoms written.
    """
    n, a = _frame_arrays("final", free)
    side = np.asarray(walls["side"], np.int64)
    nw = side.size
    if nw == 0 or not ((side == 0).any() and (side == 1).any()):
        raise ValueError("a LAMMPS data file needs grains of both walls")
    wr = 0.5 * float(wall_diameter)
    ids = np.concatenate([a["id"], np.asarray(walls["id"], np.int64)])
    if np.unique(ids).size != ids.size:
        raise ValueError("free grains and wall grains share ids")
    types = np.concatenate([np.full(n, DATA_TYPES["free_types"], np.int64),
                            np.where(side == 0, DATA_TYPES["bottom_wall_types"],
                                     DATA_TYPES["top_wall_types"])])
    radius = np.concatenate([a["radius"], np.full(nw, wr)])
    mass = np.concatenate([np.broadcast_to(np.asarray(masses, float), (n,)),
                           np.full(nw, float(wall_mass))])
    col = {k: np.concatenate([a[k], np.asarray(walls[k], float)])
           for k in ("x", "y", "vx", "vy")}
    omega = np.concatenate([a.get("omega", np.zeros(n)), np.zeros(nw)])
    wy = np.asarray(walls["y"], float)
    ybot, ytop = float(wy[side == 0].min()), float(wy[side == 1].max())
    ylo, yhi = ybot - 2.0 * wr, ytop + 2.0 * wr + 0.25 * (ytop - ybot)
    order = np.argsort(ids, kind="stable")
    zeros = np.zeros(ids.size)
    with _open_out(path) as f:
        f.write(f"{title}\n\n{ids.size} atoms\n3 atom types\n\n"
                f"0 {float(length)!r} xlo xhi\n{ylo!r} {yhi!r} ylo yhi\n-0.5 0.5 zlo zhi\n\n"
                "Atoms # sphere\n\n")
        np.savetxt(f, np.column_stack([ids, types, 2.0 * radius, mass / (np.pi * radius**2),
                                       col["x"], col["y"], zeros])[order],
                   fmt=["%d", "%d"] + ["%.17g"] * 5)
        f.write("\nVelocities\n\n")
        np.savetxt(f, np.column_stack([ids, col["vx"], col["vy"], zeros, zeros, zeros,
                                       omega])[order],
                   fmt=["%d"] + ["%.17g"] * 6)
    return int(ids.size)
