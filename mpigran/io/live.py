"""A run that can be read while it runs (SPEC §8 "Live runs").

run.h5 is held open, and locked, by its writer for the whole run, and HDF5's SWMR cannot
serve it as it is laid out (groups made mid-run, a group replaced at every snapshot).
So the live part lives beside it, in two plain files that rank 0 keeps current and any
process on any host can read without a lock:

``status.json``
    replaced atomically (a temporary file, then ``os.replace``) at every heartbeat:
    state, stage, step, rate, ETA, the last row, the stage results so far, the last
    checkpoint, host, pid and the heartbeat time. A reader sees the old file or the new
    one, never a mixture.
``series.live``
    the series rows, appended one record per output as they are measured (one
    ``write`` each, not buffered): a JSON header line naming the columns, then
    fixed-size little-endian records of 8-byte columns and an 8-byte check word (the
    XOR of the record's words, its row number and a constant). A reader keeps whole
    records whose check word holds and stops at the first that does not, so a row
    being written (or a stale page of a network file system) is never returned.

A reader is at most one output (``series_every`` steps) behind the run for the series,
and one heartbeat for the status. When the run ends its writer closes run.h5 first and
then writes the final state into status.json, so a reader that sees ``finished``,
``stopped`` or ``failed`` can open run.h5 (which keeps SPEC §5's layout).
"""

from __future__ import annotations

import functools
import json
import operator
import os
import socket
import struct
import time

import numpy as np

STATUS = "status.json"
SERIES = "series.live"
_FORMAT = "mpigran-live-series"
_MAGIC_INT = 0x6D70_6772_616E_0001               # "mpgran" and a version
_MAGIC = np.uint64(_MAGIC_INT)
ENDED = ("finished", "stopped", "failed")

__all__ = ["STATUS", "SERIES", "LiveSeries", "read_live_series", "write_status",
           "read_status", "verdict"]


def duration(seconds):
    """A short human duration: "42 s", "3.5 min", "2.1 h" ("?" when unknown)."""
    if seconds is None or not np.isfinite(seconds):
        return "?"
    if seconds < 120:
        return f"{seconds:.0f} s"
    if seconds < 7200:
        return f"{seconds / 60:.1f} min"
    return f"{seconds / 3600:.1f} h"


def _check_words(words, first_row):
    """The check word of each record (rows of uint64 words)."""
    rows = np.arange(first_row, first_row + words.shape[0], dtype=np.uint64)
    return np.bitwise_xor.reduce(words, axis=1) ^ rows ^ _MAGIC


class LiveSeries:
    """The writer of series.live (rank 0). ``names``/``kinds``: the columns and their
    kinds ('i' int64, 'f' float64), fixed by the run's first row."""

    def __init__(self, path, names, kinds, keep_rows=None):
        self.path = str(path)
        self.names = list(names)
        self.kinds = list(kinds)
        header = json.dumps({"format": _FORMAT, "version": 1, "names": self.names,
                             "kinds": self.kinds}) + "\n"
        self._header = header.encode()
        self._dtype = np.dtype([(n, "<i8" if k == "i" else "<f8") for n, k in
                                zip(self.names, self.kinds)] + [("_check", "<u8")])
        if keep_rows is None:
            with open(self.path + ".tmp", "wb") as f:
                f.write(self._header)
            os.replace(self.path + ".tmp", self.path)
            self.rows = 0
        else:
            # a restart: keep the rows up to the checkpoint
            self.rows = int(keep_rows)
            os.truncate(self.path, len(self._header) + self.rows * self._dtype.itemsize)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_APPEND)
        fmt = "<" + "".join("q" if k == "i" else "d" for k in self.kinds)
        self._pack = struct.Struct(fmt).pack
        self._words = struct.Struct(f"<{len(self.kinds)}Q").unpack

    @classmethod
    def from_rows(cls, path, series, n_rows):
        """A fresh series.live holding the first ``n_rows`` rows of ``series`` (name ->
        array, run.h5's /series): what a restart makes when the file is missing or does
        not match run.h5."""
        names = list(series)
        kinds = ["i" if np.asarray(series[k]).dtype.kind in "iub" else "f" for k in names]
        live = cls(path, names, kinds)
        if n_rows:
            live._write(np.column_stack([np.asarray(series[k][:n_rows]).astype(
                np.int64 if kd == "i" else np.float64).view(np.uint64)
                for k, kd in zip(names, kinds)]))
        return live

    def append(self, row):
        """One row (a dict with every column): one ``write``."""
        payload = self._pack(*[int(row[k]) if kd == "i" else float(row[k])
                               for k, kd in zip(self.names, self.kinds)])
        check = functools.reduce(operator.xor, self._words(payload), 0)
        check ^= self.rows ^ _MAGIC_INT
        os.write(self._fd, payload + struct.pack("<Q", check))
        self.rows += 1

    def _write(self, words):
        rec = np.empty(words.shape[0], self._dtype)
        flat = rec.view(np.uint64).reshape(words.shape[0], len(self.names) + 1)
        flat[:, :-1] = words
        flat[:, -1] = _check_words(words, self.rows)
        os.write(self._fd, rec.tobytes())
        self.rows += words.shape[0]

    def close(self):
        if self._fd is not None:
            os.close(self._fd)
            self._fd = None


def read_live_series(path):
    """(columns, n_rows) of a series.live: every whole record whose check word holds, up
    to the first that does not. None when the file is missing or not a live series."""
    try:
        with open(path, "rb") as f:
            data = f.read()
    except OSError:
        return None
    end = data.find(b"\n")
    if end < 0:
        return None
    try:
        head = json.loads(data[:end])
    except ValueError:
        return None
    if not isinstance(head, dict) or head.get("format") != _FORMAT:
        return None
    names, kinds = head["names"], head["kinds"]
    width = len(names) + 1
    body = data[end + 1:]
    n = len(body) // (8 * width)
    words = np.frombuffer(body[:n * 8 * width], dtype="<u8").reshape(n, width)
    bad = np.flatnonzero(_check_words(words[:, :-1], 0) != words[:, -1])
    if bad.size:
        n = int(bad[0])
        words = words[:n]
    cols = {}
    for j, (k, kd) in enumerate(zip(names, kinds)):
        cols[k] = words[:, j].copy().view(np.int64 if kd == "i" else np.float64)
    return cols, n


def write_status(out_dir, status):
    """Replace out_dir/status.json atomically with ``status`` (a JSON-able dict)."""
    path = os.path.join(out_dir, STATUS)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(status, f, allow_nan=True)
    os.replace(tmp, path)


def read_status(out_dir):
    """The status dict of a run directory, or None (no status.json: a run made before
    live runs, or one that has not started)."""
    try:
        with open(os.path.join(out_dir, STATUS)) as f:
            return json.load(f)
    except (OSError, ValueError):
        return None


def _pid_alive(pid):
    try:
        os.kill(int(pid), 0)
    except ProcessLookupError:
        return False
    except (PermissionError, OSError, ValueError):
        return True
    return True


def stale_after(status):
    """Seconds without a heartbeat after which a run on another host is taken as dead:
    ten of its own heartbeat intervals (the longest it has seen between two), at least
    two minutes."""
    return max(120.0, 10.0 * float(status.get("heartbeat_interval", 10.0)))


def verdict(status, now=None):
    """'running', 'finished', 'stopped', 'failed' or 'dead' (the status says running but
    its process is gone: on this host, no such pid; on another, no heartbeat for
    ``stale_after``)."""
    state = status.get("state")
    if state in ENDED:
        return state
    now = time.time() if now is None else now
    if status.get("host") == socket.gethostname():
        if not _pid_alive(status.get("pid", -1)):
            return "dead"
    if now - float(status.get("heartbeat", 0.0)) > stale_after(status):
        return "dead"
    return "running"
