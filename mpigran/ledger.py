"""The results ledger (SPEC §8): studies that outlive one machine.

A sweep point that finishes is recorded in one small JSON file,
``docs/data/<study>/<point>.json``, committed in the repository: the resolved scene
(so the point can be rerun as it stands), its hash, the protocol version, the main
parameters, where and how it ran (ranks, version, commit, CPU, libraries, wall time,
steps) and every stage's results under its ``/results/<i>_<type>`` name. Drivers skip a
point whose file has the same scene hash and protocol; ``mpigran report`` reads ledger
files as it reads run directories; ``mpigran rerun POINT.json`` runs the point again
and says whether its results came out bit for bit the same.

The protocol string names each stage's rule version in the scene's order, e.g.
``compact.1+relax.1+step_strain.2``: a change of one stage's rule makes exactly the
points that use that stage stale.
"""
from __future__ import annotations

import hashlib
import json
import math
import os
import platform
import subprocess
import tomllib
import numpy as np

from .io.runfile import ResultsRun, ranks_by_attempt

# Bump a stage's number whenever its rule changes (what it does, when it ends, what it
# reports): every ledger point made under the old rule is then rerun by the drivers.
RULES = {
    "compact": 1,
    "relax": 1,
    "step_strain": 2,      # 2: SPEC §8's end rule (stress drift, G_err), 2026-12-15
    "shear_cvbc": 1,
    "shear_cfbc": 2,       # 2: the ramp on its own step grid, 2026-12-14
}

FORMAT = "mpigran-ledger-point"

__all__ = ["RULES", "protocol", "scene_hash", "provenance", "record", "write_point",
           "read_point", "matches", "LedgerRun", "compare_results"]


def protocol(scene_text: str) -> str:
    """The protocol string of a resolved scene (its stages' rule versions in order)."""
    stages = tomllib.loads(scene_text).get("stages", [])
    return "+".join(f"{st['type']}.{RULES[st['type']]}" for st in stages)


def scene_hash(scene_text: str) -> str:
    """sha256 of the resolved scene text (``Scene.to_toml``, which is canonical)."""
    return hashlib.sha256(scene_text.encode()).hexdigest()


def git_commit():
    """The commit of this mpigran's source tree (``+dirty`` if changed), or None."""
    here = os.path.dirname(os.path.abspath(__file__))
    try:
        head = subprocess.run(["git", "-C", here, "rev-parse", "HEAD"], capture_output=True,
                              text=True, timeout=10)
        if head.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", here, "status", "--porcelain", "--", "."],
                               capture_output=True, text=True, timeout=10)
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _cpu():
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or platform.machine()


def provenance(mpi=None) -> dict:
    """Where and with what this process runs: commit, CPU, host, library versions
    (``mpi``: ``domain.mpi_versions()``, the mpi4py and MPI library versions)."""
    import numpy
    import numba
    libs = {"python": platform.python_version(), "numpy": numpy.__version__,
            "numba": numba.__version__, **(mpi or {})}
    return {"commit": git_commit(), "cpu": _cpu(), "host": platform.node(),
            "libraries": libs}


def _plain(v):
    if hasattr(v, "item"):
        v = v.item()
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)            # JSON has no NaN: kept as text, read back as float
    return v


def _jsonable(v):
    """Nested dicts/lists of plain values (numpy scalars, NaN as text, int keys kept)."""
    if isinstance(v, dict):
        return {str(k): _jsonable(x) for k, x in v.items()}
    if isinstance(v, (list, tuple)):
        return [_jsonable(x) for x in v]
    if hasattr(v, "item"):
        v = v.item()
    return _plain(v)


def _unplain(v):
    if v in ("nan", "inf", "-inf"):
        return float(v)
    return v


def _below(u, r):
    """Area of a disk of radius r below the height u measured from its centre."""
    u = np.clip(u, -r, r)
    return u * np.sqrt(np.maximum(r * r - u * u, 0.0)) + r * r * (np.arcsin(u / r) + 0.5 * np.pi)


def band_fractions(y, r, length, y_lo, y_hi, width=2.0):
    """Solid fraction of the bands ``width`` thick next to each wall and of the interior
    between them: the exact area of every disk inside each band (disks cut by a band's
    edges count in part) over the band's area. y_lo, y_hi: the walls' inner tangent
    lines."""
    y, r = np.asarray(y, float), np.asarray(r, float)
    edges = {"bottom": (y_lo, y_lo + width), "interior": (y_lo + width, y_hi - width),
             "top": (y_hi - width, y_hi)}
    out = {"width": float(width)}
    for name, (a, b) in edges.items():
        if b <= a:
            out[name] = float("nan")
            continue
        area = np.sum(_below(b - y, r) - _below(a - y, r))
        out[name] = float(area / (length * (b - a)))
    return out


def record(run_dir, study: str | None = None) -> dict:
    """The ledger record of a finished run directory."""
    from .io import open_run
    run = open_run(run_dir)
    text = run.scene_text
    scene = tomllib.loads(text)
    status = getattr(run, "status", None) or {}
    prov = status.get("provenance") or provenance()
    grains = scene.get("grains", {})
    stages = scene.get("stages", [])
    rec = {"format": FORMAT, "name": scene.get("name"), "study": study,
           "scene": text, "scene_hash": scene_hash(text), "protocol": protocol(text),
           "seed": grains.get("seed"), "n_side": grains.get("n_side"),
           "mu": scene.get("contact", {}).get("mu", 0.5)}
    shear = [st for st in stages if st["type"].startswith("shear_")]
    if shear:
        st = shear[-1]
        rec["velocity"] = st.get("velocity")
        rec["shear_rate"] = st.get("shear_rate")
        rec["normal_stress"] = st.get("normal_stress")
        if any(k.endswith(st["type"]) for k in run.results):
            # the analysis that needs the series and snapshots (eta, gas and chains),
            # kept so that the report needs only the ledger on another machine
            from .analysis.critical import run_measures
            rec["measures"] = _jsonable(run_measures(str(run_dir), st["type"]))
    else:
        rec["nu"] = scene.get("box", {}).get("solid_fraction")
    steps = int(run.series["step"][-1]) if len(run.series.get("step", [])) else \
        status.get("step")
    wall = None
    if "started" in status and "heartbeat" in status:
        # this attempt's time and that of the attempts before a restart
        wall = round(float(status["heartbeat"]) - float(status["started"])
                     + float(status.get("wall_before", 0.0)), 3)
    final, walls = run.final, run.walls
    if final and walls and "y" in walls:
        wr = 0.5 * float(scene.get("walls", {}).get("grain_diameter", 1.0))
        side = np.asarray(walls["side"])
        wy = np.asarray(walls["y"], float)
        rec["bands"] = band_fractions(final["y"], final["radius"], float(walls["length"][0]),
                                      float(wy[side == 0].max()) + wr,
                                      float(wy[side == 1].min()) - wr)
    # the first attempt's rank count, and every attempt's (a restart may use another)
    rec.update({"ranks": int(run.attrs.get("ranks", 1)),
                "ranks_by_attempt": ranks_by_attempt(run.attrs),
                "version": run.attrs.get("mpigran_version"), "commit": prov.get("commit"),
                "cpu": prov.get("cpu"), "host": prov.get("host"),
                "libraries": prov.get("libraries"), "wall_s": wall, "steps": steps,
                "results": {k: {a: _plain(v) for a, v in res.items()}
                            for k, res in run.results.items()}})
    return rec


def write_point(path, rec) -> None:
    """Write a ledger file atomically (a reader or a crash never leaves half a file)."""
    path = str(path)
    os.makedirs(os.path.dirname(os.path.abspath(path)), exist_ok=True)
    tmp = f"{path}.{os.getpid()}.tmp"
    with open(tmp, "w") as f:
        json.dump(rec, f, indent=1, allow_nan=False)
        f.write("\n")
    os.replace(tmp, path)


def read_point(path) -> dict | None:
    """The record in a ledger file, or None if it is missing or not a ledger point."""
    try:
        with open(path) as f:
            rec = json.load(f)
    except (OSError, ValueError):
        return None
    if not isinstance(rec, dict) or rec.get("format") != FORMAT:
        return None
    rec["results"] = {k: {a: _unplain(v) for a, v in res.items()}
                      for k, res in rec.get("results", {}).items()}
    m = rec.get("measures")
    if m:
        rec["measures"] = {k: _unplain(v) for k, v in m.items()}
        c = m.get("chains") or {}
        if "island_size_distribution" in c:
            c["island_size_distribution"] = {int(k): int(n) for k, n in
                                             c["island_size_distribution"].items()}
        c.update({k: _unplain(v) for k, v in c.items() if k != "island_size_distribution"})
    return rec


def matches(path, scene_text: str) -> bool:
    """Whether the ledger file at ``path`` holds this scene under today's protocol."""
    rec = read_point(path)
    return (rec is not None and rec.get("scene_hash") == scene_hash(scene_text)
            and rec.get("protocol") == protocol(scene_text))


class LedgerRun(ResultsRun):
    """A ledger point seen as a run (what ``mpigran report`` needs of ``io.Run``):
    its scene and results; no series, snapshots or final state."""

    state = "finished"
    status = None

    def __init__(self, path, rec=None):
        self.path = str(path)
        self.rec = rec if rec is not None else read_point(path)
        if self.rec is None:
            from .io import InputError
            raise InputError(path, "not a ledger point file")
        self.attrs = {"mpigran_version": self.rec.get("version"),
                      "scene": self.rec["scene"], "ranks": self.rec.get("ranks", 1)}
        self.results = self.rec["results"]
        self.series = {}

    @property
    def scene_text(self) -> str:
        return self.rec["scene"]

    def __repr__(self):
        return f"LedgerRun({self.path!r}, {len(self.results)} results)"


def compare_results(a: dict, b: dict) -> list:
    """(result, key, a, b) of every result value that differs between two ``results``
    dicts (bitwise for floats; NaN equals NaN), keys missing on one side included."""
    out = []
    for name in sorted(set(a) | set(b)):
        ra, rb = a.get(name, {}), b.get(name, {})
        for k in sorted(set(ra) | set(rb)):
            va, vb = ra.get(k), rb.get(k)
            same = va == vb or (isinstance(va, float) and isinstance(vb, float)
                                and math.isnan(va) and math.isnan(vb))
            if not same:
                out.append((name, k, va, vb))
    return out
