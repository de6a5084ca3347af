"""Run directories as analysis sees them: which stages a run has results for, its
series and the rows of its shear stage (the steady part is the stage's second half).

Also the paper's numbers (``PAPER``) for side-by-side tables."""
from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ..io import InputError, open_run


# The paper's numbers (its text on Figures 2 and 4), for side-by-side tables.
PAPER = {
    "static": {0.0: {"nu_c": (0.83, 0.01), "alpha": (0.5, 0.1)},
               0.5: {"nu_c": (0.805, 0.01), "alpha": (0.3, 0.05)}},
    "cfbc": [  # mu, v, N, <nu>, std, <Z>, std
        (0.5, 1e-4, 1e-6, 0.806, 0.002, 1.92, 0.13),
        (0.5, 1e-4, 1e-3, 0.809, 0.003, 2.86, 0.06),
    ],
    "cfbc_nu_c": {0.5: 0.805, 0.0: 0.835},
    "cvbc_eta": {"below": 0.0, "above": -2.0},
}

SHEAR = ("shear_cvbc", "shear_cfbc")


def stage_result(results, stage_type, last=True):
    """(stage index, attrs) of the last (or first) result of a stage type among a run's
    results (keyed "<index>_<type>"), or (None, None)."""
    hits = [(int(k.partition("_")[0]), v) for k, v in results.items()
            if k.partition("_")[2] == stage_type and k.partition("_")[0].isdigit()]
    if not hits:
        return None, None
    return hits[-1] if last else hits[0]


@dataclass
class RunInfo:
    """One run directory, classified by the stages it has results for."""

    path: str
    run: object                      # mpigran.io.Run
    scene: dict                      # the resolved scene (TOML parsed)
    name: str
    mu: float
    count: int
    seed: int
    kinds: set = field(default_factory=set)   # {"static", "shear_cvbc", "shear_cfbc"}

    @property
    def results(self):
        return self.run.results

    @property
    def series(self):
        return self.run.series

    @property
    def size_label(self):
        n = int(round(math.sqrt(self.count)))
        return f"{n}x{n}" if n * n == self.count else f"{self.count}"

    def result(self, stage_type, last=True):
        """(index, attrs) of the last (or first) result of a stage type, or (None, None)."""
        return stage_result(self.results, stage_type, last)

    def stage(self, index):
        stages = self.scene.get("stages", [])
        return stages[index] if index is not None and 0 <= index < len(stages) else {}


_NOT_LEDGER = ("status.json", "summary.json")


def _run_files(dirs):
    """run.h5 files and results-ledger points (``docs/data/<study>/*.json``, SPEC §8)
    under each given directory (a run dir, a ledger file, or a tree of them)."""
    seen = []
    for d in dirs:
        p = Path(d)
        if p.is_file() and p.suffix in (".h5", ".json"):
            cands = [p]
        elif (p / "run.h5").is_file():
            cands = [p / "run.h5"]
        elif p.is_dir():
            cands = sorted(p.rglob("run.h5"))
            cands += sorted(j for j in p.rglob("*.json") if j.name not in _NOT_LEDGER
                            and not (j.parent / "run.h5").is_file())
        else:
            raise InputError(d, "no such run directory")
        for c in cands:
            c = c.resolve()
            if c not in seen:
                seen.append(c)
    return seen


def _open(f):
    """A run directory's run, or a ledger point's (None for other JSON files)."""
    if f.suffix != ".json":
        return open_run(f)
    from ..ledger import LedgerRun, read_point
    rec = read_point(f)
    return LedgerRun(f, rec) if rec is not None else None


def load_runs(dirs, warn=None):
    """RunInfo of every run.h5 and ledger point found in ``dirs`` (run directories,
    ledger files, or trees of them). A ledger point of a scene also present as a run
    directory is counted once (the run directory).

    Unreadable files are skipped (reported through ``warn(message)`` if given)."""
    from ..ledger import scene_hash
    out, hashes = [], set()
    for f in sorted(_run_files(dirs), key=lambda f: f.suffix == ".json"):
        try:
            run = _open(f)
            if run is None:
                continue
            scene = tomllib.loads(run.scene_text) if run.scene_text else {}
        except (InputError, OSError, ValueError) as e:
            if warn:
                warn(f"skipped {f}: {e}")
            continue
        h = scene_hash(run.scene_text) if run.scene_text else None
        if h is not None and h in hashes:
            continue
        hashes.add(h)
        path = str(f.parent) if f.suffix != ".json" else str(f.with_suffix(""))
        grains = scene.get("grains", {})
        count = grains.get("count") or (grains.get("n_side", 0) ** 2)
        info = RunInfo(path=path, run=run, scene=scene,
                       name=scene.get("name", Path(path).name),
                       mu=float(scene.get("contact", {}).get("mu", float("nan"))),
                       count=int(count), seed=int(grains.get("seed", 0)))
        types = {k.partition("_")[2] for k in run.results}
        planned = {st.get("type") for st in scene.get("stages", [])}
        if "step_strain" in types or ("relax" in types and not planned & set(SHEAR)):
            info.kinds.add("static")
        state = getattr(run, "state", "finished")
        if state != "finished" and warn:
            warn(f"{info.path}: {state} (stage {len(run.results) + 1} of "
                 f"{len(planned and scene['stages'])}): only its finished stages are "
                 "reported")
        info.kinds |= types & set(SHEAR)
        if not info.kinds and warn:
            warn(f"{info.path}: no relax, step_strain or shear results (unfinished run?)")
        out.append(info)
    return out


STEADY_FROM = 0.5   # the steady state is the second half of a shear stage (as its results)


def _steady(mask):
    """The rows of the second half of a stage (mask of the stage's rows)."""
    idx = np.flatnonzero(mask)
    keep = np.zeros_like(mask)
    keep[idx[int(idx.size * STEADY_FROM):]] = True
    return keep


def _shear_rows(info, kind):
    """Series rows of the shear stage of a run (mask), its stage index and results."""
    idx, res = info.result(kind)
    s = info.series
    if idx is None or "stage" not in s:
        return None, None, None
    return s["stage"] == idx, idx, res
