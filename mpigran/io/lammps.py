"""LAMMPS ``atom_style sphere`` data files: read as an initial state, written from a
run's final state (LAMMPS and ``[init] lammps_data`` both read what is written)."""

from __future__ import annotations

import gzip
import json
import os

import numpy as np

from .errors import InputError
from .export import _frame_arrays, _open_out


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
