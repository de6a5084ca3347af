"""Files in and out: run.h5, checkpoints, LAMMPS data, OVITO exports, live status.

This package is the only user of h5py (one import, in ``h5``), so the on-disk layout
(SPEC section 5) lives here and nowhere else. Every writer here is meant to be called on
one rank (rank 0); gathering is the caller's business.

    errors      InputError, the one-line error of a bad file
    h5          HDF5 plumbing: attributes, array trees, streamed datasets
    runfile     run.h5: the writer (RunFile) and the reader (open_run, Run)
    checkpoint  atomic checkpoints, read whole or by rank
    lammps      LAMMPS data files in and out
    export      XYZ and LAMMPS dump trajectories for OVITO
    live        status.json and series.live: a run read while it runs
"""

from .errors import InputError
from .h5 import Streamed
from .runfile import RunFile, Run, LiveRun, open_run
from .live import LiveSeries, read_status, write_status, verdict
from .checkpoint import write_checkpoint, read_checkpoint, read_checkpoint_attrs
from .lammps import read_lammps_data, write_lammps_data, lammps_data_init, DATA_TYPES
from .export import write_xyz, write_lammps_dump

__all__ = [
    "InputError",
    "Streamed",
    "RunFile",
    "Run",
    "open_run",
    "LiveRun",
    "LiveSeries",
    "read_status",
    "write_status",
    "verdict",
    "write_checkpoint",
    "read_checkpoint",
    "read_checkpoint_attrs",
    "read_lammps_data",
    "write_lammps_data",
    "lammps_data_init",
    "DATA_TYPES",
    "write_xyz",
    "write_lammps_dump",
]
