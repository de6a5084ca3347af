"""Checkpoints: written atomically (a crash mid-write keeps the previous file), read
whole or, on each rank of a restart, only that rank's grains."""

from __future__ import annotations

import os

import numpy as np

from .errors import InputError
from .h5 import h5py, _read_arrays, _read_attrs, _set_attrs, _write_arrays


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
