"""HDF5 plumbing shared by the run file and the checkpoints. The only module of
mpigran that imports h5py; its siblings take ``h5py`` from here."""

from __future__ import annotations

import h5py
import numpy as np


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
