"""Trajectories for OVITO: extended XYZ and LAMMPS text dumps."""

from __future__ import annotations

import gzip

import numpy as np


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
