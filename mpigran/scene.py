"""Scene files (SPEC §5, §7): the only module that knows the TOML key names.

Text -> tomllib -> ``--set`` overrides -> validation -> frozen dataclasses. Overrides are
applied to the raw tables before validation so that an override is checked exactly like
a value written in the file. ``Scene.to_toml`` writes the resolved scene (every default
filled in) so that a run directory records exactly what ran and reads back to an equal
Scene.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable, Iterable

__all__ = [
    "SceneError",
    "Grains",
    "Contact",
    "Box",
    "Walls",
    "Run",
    "Init",
    "Output",
    "Stage",
    "Scene",
    "STAGE_TYPES",
    "SHEAR_TYPES",
    "load_scene",
    "parse_scene",
]


class SceneError(ValueError):
    """A bad scene. The message is one line and starts with the offending key."""

    def __init__(self, message: str):
        # The CLI prints this message alone (no traceback), so it must stay one line
        # whatever text the user put in a key or value.
        super().__init__(" ".join(str(message).splitlines()))


# ----------------------------------------------------------------------------- records

STAGE_TYPES = ("compact", "relax", "step_strain", "shear_cvbc", "shear_cfbc")
SHEAR_TYPES = ("shear_cvbc", "shear_cfbc")

_DURATION_KEYS = ("steps", "time", "strain")
_DRIVE_KEYS = ("velocity", "shear_rate")
_RELAX_KEYS = ("damping", "ke_threshold", "max_steps")

# Keys a stage of each type may carry besides `type`, in the order to_toml writes them.
_STAGE_KEYS: dict[str, tuple[str, ...]] = {
    "compact": ("speed", "damping", "max_steps", "normal_stress"),
    "relax": _RELAX_KEYS,
    "step_strain": ("strain",) + _RELAX_KEYS + ("drift_tolerance", "drift_window",
                                                "drift_floor"),
    "shear_cvbc": _DURATION_KEYS + _DRIVE_KEYS,
    "shear_cfbc": _DURATION_KEYS + _DRIVE_KEYS + ("normal_stress", "ramp_time"),
}

# Damping is off in every measured stage (SPEC §2), so shear stages get 0.0 and no key.
_STAGE_DEFAULTS: dict[str, dict[str, Any]] = {
    "compact": {"speed": 0.05, "damping": 0.02},
    "relax": {"damping": 0.02, "ke_threshold": 1e-14, "max_steps": 500000},
    # drift_*: SPEC §8's end rule of the two held-wall phases (protocols.StepStrain)
    "step_strain": {"strain": 1e-5, "damping": 0.02, "ke_threshold": 1e-14, "max_steps": 500000,
                    "drift_tolerance": 1e-3, "drift_window": 0.0, "drift_floor": 1e-6},
    "shear_cvbc": {"damping": 0.0},
    "shear_cfbc": {"damping": 0.0, "ramp_time": 0.0},
}


def stage_default(stage_type: str, key: str) -> Any:
    """The default of a stage key (what a scene that does not give it resolves to)."""
    return _STAGE_DEFAULTS[stage_type][key]


@dataclass(frozen=True)
class Grains:
    count: int | None = None
    n_side: int | None = None
    radius_mean: float = 0.5
    radius_std: float = 0.25
    radius_min: float = 0.1
    radius_max: float = 0.9
    mass: float = 1.0
    mass_model: str = "equal"
    seed: int = 1

    def __post_init__(self):
        if self.n_side is not None and self.count is None:
            object.__setattr__(self, "count", self.n_side * self.n_side)


@dataclass(frozen=True)
class Contact:
    kn: float = 1.0
    ks: float = 0.5
    gamma: float = 1.0
    mu: float = 0.5
    clamp_attraction: bool = False


@dataclass(frozen=True)
class Box:
    solid_fraction: float | None = None
    length: float | None = None


@dataclass(frozen=True)
class Walls:
    grain_diameter: float = 1.0
    mass: float | None = None  # None: the sum of the wall's grains' masses


@dataclass(frozen=True)
class Run:
    dt: str | float = "auto"
    skin: float = 0.2


@dataclass(frozen=True)
class Init:
    lammps_data: str | None = None  # absolute path once parsed
    free_types: tuple[int, ...] = (1,)
    bottom_wall_types: tuple[int, ...] = (2,)
    top_wall_types: tuple[int, ...] = (3,)
    tile_x: int = 1
    soft_start: bool = False


@dataclass(frozen=True)
class Output:
    series_every: int = 100
    snapshot_every: int = 0
    contacts: bool = False
    checkpoint_every: int = 0
    # true: every stage; "shear": the shear stages only (static stages run force loops
    # compiled without it); false: none
    energy_audit: bool | str = "shear"


@dataclass(frozen=True)
class Stage:
    """One protocol stage. Keys that do not apply to `type` are None (damping: 0.0).

    `strain` is the stage length for shear stages and the step strain eps for
    step_strain (SPEC §7 uses one key name for both).
    """

    type: str
    steps: int | None = None
    time: float | None = None
    strain: float | None = None
    velocity: float | None = None
    shear_rate: float | None = None
    normal_stress: float | None = None
    speed: float | None = None
    damping: float | None = None
    ke_threshold: float | None = None
    max_steps: int | None = None
    ramp_time: float | None = None
    drift_tolerance: float | None = None
    drift_window: float | None = None
    drift_floor: float | None = None

    def __post_init__(self):
        if self.type not in _STAGE_DEFAULTS:
            raise SceneError(f"type: unknown stage type {_show(self.type)}, expected one of "
                             f"{', '.join(STAGE_TYPES)}")
        for k, v in _STAGE_DEFAULTS[self.type].items():
            if getattr(self, k) is None:
                object.__setattr__(self, k, v)

    @property
    def is_shear(self) -> bool:
        return self.type in SHEAR_TYPES

    @property
    def eps(self) -> float | None:
        """The step strain of a step_strain stage, else None."""
        return self.strain if self.type == "step_strain" else None

    @property
    def duration(self) -> tuple[str, float] | None:
        """('steps' | 'time' | 'strain', value) for a shear stage, else None."""
        if not self.is_shear:
            return None
        for k in _DURATION_KEYS:
            if getattr(self, k) is not None:
                return k, getattr(self, k)
        return None

    @property
    def drive(self) -> tuple[str, float] | None:
        """('velocity' | 'shear_rate', value) for a shear stage, else None."""
        if not self.is_shear:
            return None
        for k in _DRIVE_KEYS:
            if getattr(self, k) is not None:
                return k, getattr(self, k)
        return None

    def _plain(self) -> dict[str, Any]:
        out: dict[str, Any] = {"type": self.type}
        for k in _STAGE_KEYS[self.type]:
            v = getattr(self, k)
            if v is not None:
                out[k] = v
        return out


@dataclass(frozen=True)
class Scene:
    name: str
    grains: Grains
    contact: Contact
    box: Box
    walls: Walls
    run: Run
    init: Init
    output: Output
    stages: tuple[Stage, ...]
    # Only used to resolve relative paths while parsing (they are stored absolute), so a
    # resolved scene re-read from a run directory still compares equal.
    source_dir: Path = field(default=Path("."), compare=False)

    def to_toml(self) -> str:
        """The resolved scene as TOML; parse_scene reads it back to an equal Scene."""
        doc: dict[str, Any] = {"name": self.name}
        grains = _plain(self.grains)
        if self.grains.n_side is not None:
            grains.pop("count", None)  # count is derived; writing both is an error
        doc["grains"] = grains
        for tname in ("contact", "box", "walls", "run", "init", "output"):
            doc[tname] = _plain(getattr(self, tname))
        doc["stages"] = [s._plain() for s in self.stages]
        return _dumps(doc)

    def with_overrides(self, overrides: Iterable[str]) -> "Scene":
        """A new scene with `--set`-style overrides applied to the resolved scene."""
        return parse_scene(self.to_toml(), self.source_dir, overrides)


def _plain(record) -> dict[str, Any]:
    out = {}
    for f in dataclasses.fields(record):
        v = getattr(record, f.name)
        if v is not None:
            out[f.name] = list(v) if isinstance(v, tuple) else v
    return out


# ----------------------------------------------------------------------------- loading

def load_scene(path: str | os.PathLike, overrides: Iterable[str] = ()) -> Scene:
    """Read, override and validate the scene file at `path`."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except FileNotFoundError:
        raise SceneError(f"{path}: no such scene file") from None
    except IsADirectoryError:
        raise SceneError(f"{path}: is a directory, not a scene file") from None
    except OSError as e:
        raise SceneError(f"{path}: cannot read scene file: {e.strerror or e}") from None
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError as e:
        raise SceneError(f"{path}: not UTF-8 text (byte {e.start})") from None
    return _parse(text, Path(os.path.abspath(p)).parent, overrides, True, origin=str(path))


def parse_scene(text: str, source_dir: str | os.PathLike, overrides: Iterable[str] = (),
                *, check_files: bool = True) -> Scene:
    """Parse scene TOML `text`; relative paths resolve against `source_dir`.

    check_files=False skips the existence check of init.lammps_data (for re-reading a
    resolved scene stored in run.h5 on a machine that does not have the data file).
    """
    return _parse(text, Path(source_dir), overrides, check_files, origin="scene")


def _parse(text, source_dir: Path, overrides, check_files: bool, origin: str) -> Scene:
    if not isinstance(text, str):
        raise SceneError(f"{origin}: scene text must be str, got {type(text).__name__}")
    try:
        doc = tomllib.loads(text)
    except (ValueError, RecursionError) as e:  # TOMLDecodeError is a ValueError
        raise SceneError(f"{origin}: invalid TOML: {e}") from None
    if isinstance(overrides, str):  # a lone string would otherwise be split into chars
        overrides = [overrides]
    for item in overrides:
        _apply_override(doc, item)
    return _build(doc, Path(os.path.abspath(source_dir)), check_files)


# ----------------------------------------------------------------------------- overrides

_INDEX = re.compile(r"[0-9]+")


def _parse_value(raw: str) -> Any:
    try:
        parsed = tomllib.loads("v = " + raw)
    except (ValueError, RecursionError):
        return raw
    # A value with a newline could smuggle in extra keys; take such input literally.
    if list(parsed) != ["v"]:
        return raw
    return parsed["v"]


def _apply_override(doc: dict, item: Any) -> None:
    shown = _toml_str(item) if isinstance(item, str) else _show(item)
    if not isinstance(item, str) or "=" not in item:
        raise SceneError(f"--set {shown}: expected dotted.key=value")
    key, _, raw = item.partition("=")
    key = key.strip()
    parts = key.split(".")
    if not key or any(not p.strip() for p in parts):
        raise SceneError(f"--set {shown}: expected dotted.key=value")
    parts = [p.strip() for p in parts]
    value = _parse_value(raw.strip())

    node: Any = doc
    for depth, part in enumerate(parts):
        here = ".".join(parts[: depth + 1])
        last = depth == len(parts) - 1
        if isinstance(node, list):
            idx = _list_index(part, node, here)
            if last:
                node[idx] = value
                return
            node = node[idx]
        else:
            if last:
                node[part] = value
                return
            if part not in node:
                if node is doc and part == "stages":
                    node = []  # so the index check reports "no such stage"
                    continue
                node[part] = {}  # e.g. --set init.lammps_data=... with no [init]
            node = node[part]
        if not isinstance(node, (dict, list)):
            raise SceneError(f"{key}: cannot set, {here} is a value, not a table")


def _list_index(part: str, lst: list, here: str) -> int:
    what = "stage" if here.startswith("stages.") and here.count(".") == 1 else "entry"
    if not _INDEX.fullmatch(part):
        raise SceneError(f"{here}: {what} index must be a non-negative integer")
    idx = int(part)
    if idx >= len(lst):
        raise SceneError(f"{here}: no such {what} (there {'is' if len(lst) == 1 else 'are'} "
                         f"{len(lst)}, counted from 0)")
    return idx


# ----------------------------------------------------------------------------- validation

_INT64_MAX = 2**63 - 1
_NAME = re.compile(r"[A-Za-z0-9_.\-]+")
_BARE_KEY = re.compile(r"[A-Za-z0-9_\-]+")


def _show(v: Any, limit: int = 60) -> str:
    """A one-line rendering of a user value for error messages."""
    if isinstance(v, bool):
        s = "boolean " + ("true" if v else "false")
    elif isinstance(v, int):
        s = str(v) if abs(v) < 10**40 else f"an integer of {len(str(abs(v)))} digits"
    elif isinstance(v, float):
        s = repr(v)
    elif isinstance(v, str):
        s = "string " + _toml_str(v)
    elif isinstance(v, list):
        s = f"array of length {len(v)}"
    elif isinstance(v, dict):
        s = "table"
    else:
        s = f"{type(v).__name__} {v}"
    return s if len(s) <= limit else s[: limit - 3] + "..."


def _key(prefix: str, k: str) -> str:
    shown = k if _BARE_KEY.fullmatch(k) else _toml_str(k)
    if len(shown) > 60:
        shown = shown[:57] + "..."
    return f"{prefix}.{shown}" if prefix else shown


Check = Callable[[str, Any], Any]


def _real(desc: str, ok: Callable[[float], bool]) -> Check:
    def check(key: str, v: Any) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise SceneError(f"{key}: must be {desc}, got {_show(v)}")
        try:
            x = float(v)
        except OverflowError:
            raise SceneError(f"{key}: must be {desc}, got {_show(v)}") from None
        if not math.isfinite(x) or not ok(x):
            raise SceneError(f"{key}: must be {desc}, got {_show(v)}")
        return x
    return check


def _integer(desc: str, lo: int) -> Check:
    def check(key: str, v: Any) -> int:
        if isinstance(v, bool) or not isinstance(v, int):
            kind = "float " if isinstance(v, float) else ""
            raise SceneError(f"{key}: must be {desc}, got {kind}{_show(v)}")
        if not lo <= v <= _INT64_MAX:
            raise SceneError(f"{key}: must be {desc}, got {_show(v)}")
        return v
    return check


_POS = _real("a positive number", lambda x: x > 0)
_NONNEG = _real("a non-negative number", lambda x: x >= 0)
_FRACTION = _real("a number between 0 and 1 (exclusive)", lambda x: 0 < x < 1)
_POS_INT = _integer("a positive integer", 1)
_NONNEG_INT = _integer("a non-negative integer", 0)


def _bool(key: str, v: Any) -> bool:
    if not isinstance(v, bool):
        raise SceneError(f"{key}: must be true or false, got {_show(v)}")
    return v


def _choice(*options: str) -> Check:
    def check(key: str, v: Any) -> str:
        if not isinstance(v, str) or v not in options:
            raise SceneError(f"{key}: must be one of {', '.join(map(_toml_str, options))}, "
                             f"got {_show(v)}")
        return v
    return check


def _audit_choice(key: str, v: Any) -> bool | str:
    if isinstance(v, bool) or v == "shear":
        return v
    raise SceneError(f"{key}: must be true, false or \"shear\", got {_show(v)}")


def audited(energy_audit: bool | str, stage_type: str) -> bool:
    """Whether a stage of this type runs with the energy audit (``[output]
    energy_audit``)."""
    if energy_audit == "shear":
        return stage_type.startswith("shear")
    return bool(energy_audit)


def _dt(key: str, v: Any) -> str | float:
    if v == "auto" and isinstance(v, str):
        return v
    if isinstance(v, str):
        raise SceneError(f'{key}: must be "auto" or a positive number, got {_show(v)}')
    return _real('"auto" or a positive number', lambda x: x > 0)(key, v)


def _path(key: str, v: Any) -> str:
    if not isinstance(v, str) or not v.strip() or "\0" in v:
        raise SceneError(f"{key}: must be a file path (a non-empty string), got {_show(v)}")
    return v


def _types(key: str, v: Any) -> tuple[int, ...]:
    if not isinstance(v, list) or not v:
        raise SceneError(f"{key}: must be a non-empty array of LAMMPS atom types, got {_show(v)}")
    out = tuple(_POS_INT(f"{key}.{i}", t) for i, t in enumerate(v))
    if len(set(out)) != len(out):
        raise SceneError(f"{key}: lists an atom type twice")
    return out


# (key, check, default) per table, in the order to_toml writes them.
_GRAINS = (
    ("count", _POS_INT, None),
    ("n_side", _POS_INT, None),
    ("radius_mean", _POS, 0.5),
    ("radius_std", _NONNEG, 0.25),
    ("radius_min", _POS, 0.1),
    ("radius_max", _POS, 0.9),
    ("mass", _POS, 1.0),
    ("mass_model", _choice("equal", "area"), "equal"),
    ("seed", _NONNEG_INT, 1),
)
_CONTACT = (
    ("kn", _POS, 1.0),
    ("ks", _NONNEG, 0.5),
    ("gamma", _NONNEG, 1.0),
    ("mu", _NONNEG, 0.5),
    ("clamp_attraction", _bool, False),
)
_BOX = (
    ("solid_fraction", _FRACTION, None),
    ("length", _POS, None),
)
_WALLS = (
    ("grain_diameter", _POS, 1.0),
    ("mass", _POS, None),
)
_RUN = (
    ("dt", _dt, "auto"),
    ("skin", _POS, 0.2),
)
_INIT = (
    ("lammps_data", _path, None),
    ("free_types", _types, (1,)),
    ("bottom_wall_types", _types, (2,)),
    ("top_wall_types", _types, (3,)),
    ("tile_x", _POS_INT, 1),
    ("soft_start", _bool, False),
)
_OUTPUT = (
    ("series_every", _POS_INT, 100),
    ("snapshot_every", _NONNEG_INT, 0),
    ("contacts", _bool, False),
    ("checkpoint_every", _NONNEG_INT, 0),
    ("energy_audit", _audit_choice, "shear"),
)
_TABLES = {
    "grains": _GRAINS, "contact": _CONTACT, "box": _BOX, "walls": _WALLS,
    "run": _RUN, "init": _INIT, "output": _OUTPUT,
}
_TOP_KEYS = ("name",) + tuple(_TABLES) + ("stages",)

_STAGE_CHECKS: dict[str, Check] = {
    "steps": _POS_INT, "time": _POS, "strain": _POS,
    "velocity": _POS, "shear_rate": _POS, "normal_stress": _POS,
    "speed": _POS, "damping": _NONNEG, "ke_threshold": _POS, "max_steps": _POS_INT,
    "ramp_time": _NONNEG,
    # 0 turns the drift test off (the KE test alone); a window of 0 is the automatic one
    "drift_tolerance": _real("a non-negative number (0: no drift test)", lambda x: x >= 0),
    "drift_window": _real("a non-negative time (0: automatic)", lambda x: x >= 0),
    "drift_floor": _POS,
}


def _reject_unknown(raw: dict, allowed: Iterable[str], prefix: str) -> None:
    allowed = list(allowed)
    for k in raw:
        if k not in allowed:
            near = difflib.get_close_matches(k, allowed, n=1)
            hint = f"did you mean {near[0]}?" if near else f"expected one of {', '.join(allowed)}"
            raise SceneError(f"{_key(prefix, k)}: unknown key ({hint})")


def _table(doc: dict, tname: str) -> tuple[dict, dict]:
    """(validated values with defaults, the raw table as given)."""
    raw = doc.get(tname, {})
    if not isinstance(raw, dict):
        raise SceneError(f"{tname}: must be a table ([{tname}]), got {_show(raw)}")
    schema = _TABLES[tname]
    _reject_unknown(raw, (k for k, _, _ in schema), tname)
    values = {k: (check(f"{tname}.{k}", raw[k]) if k in raw else default)
              for k, check, default in schema}
    return values, raw


def _name(doc: dict) -> str:
    if "name" not in doc:
        raise SceneError('name: required (e.g. name = "cvbc_24x24")')
    v = doc["name"]
    if not isinstance(v, str) or not _NAME.fullmatch(v):
        raise SceneError(f"name: must be a non-empty string of letters, digits and _ . -, "
                         f"got {_show(v)}")
    # The name becomes the directory runs/<name>: "." or ".." would alias another one.
    if v.startswith("."):
        raise SceneError(f"name: must not start with '.', got {_show(v)}")
    if len(v) > 128:
        raise SceneError(f"name: must be at most 128 characters, got {len(v)}")
    return v


def _build(doc: dict, source_dir: Path, check_files: bool) -> Scene:
    _reject_unknown(doc, _TOP_KEYS, "")
    name = _name(doc)

    iv, _ = _table(doc, "init")
    if iv["lammps_data"] is not None:
        path = os.path.abspath(os.path.join(source_dir, os.path.expanduser(iv["lammps_data"])))
        if check_files and not os.path.isfile(path):
            raise SceneError(f"init.lammps_data: no such file: {path}")
        iv["lammps_data"] = path
    seen: dict[int, str] = {}
    for k in ("free_types", "bottom_wall_types", "top_wall_types"):
        for t in iv[k]:
            if t in seen:
                raise SceneError(f"init.{k}: atom type {t} is also in init.{seen[t]}")
            seen[t] = k
    from_data = iv["lammps_data"] is not None

    gv, graw = _table(doc, "grains")
    given = [k for k in ("count", "n_side") if k in graw]
    if len(given) > 1:
        raise SceneError("grains: give exactly one of count, n_side, not both")
    if not given and not from_data:
        raise SceneError("grains: exactly one of count, n_side is required "
                         "(or give init.lammps_data)")
    if gv["n_side"] is not None:
        gv["count"] = gv["n_side"] ** 2
        if gv["count"] > _INT64_MAX:
            raise SceneError(f"grains.n_side: too large, got {gv['n_side']}")
    if not gv["radius_min"] < gv["radius_mean"] < gv["radius_max"]:
        raise SceneError(f"grains.radius_mean: must lie strictly between grains.radius_min "
                         f"({gv['radius_min']!r}) and grains.radius_max ({gv['radius_max']!r}), "
                         f"got {gv['radius_mean']!r}")

    bv, braw = _table(doc, "box")
    if from_data:
        if braw:
            raise SceneError(f"box.{next(iter(braw))}: not allowed with init.lammps_data "
                             f"(the data file's x bounds give the box length)")
    elif len(braw) != 1:
        raise SceneError("box: exactly one of solid_fraction, length is required"
                         + (", not both" if braw else ""))

    tables = {t: _table(doc, t)[0] for t in ("contact", "walls", "run", "output")}
    stages = _stages(doc)

    return Scene(
        name=name,
        grains=Grains(**gv),
        contact=Contact(**tables["contact"]),
        box=Box(**bv),
        walls=Walls(**tables["walls"]),
        run=Run(**tables["run"]),
        init=Init(**iv),
        output=Output(**tables["output"]),
        stages=stages,
        source_dir=source_dir,
    )


def _stages(doc: dict) -> tuple[Stage, ...]:
    if "stages" not in doc:
        raise SceneError("stages: at least one [[stages]] table is required")
    raw = doc["stages"]
    if not isinstance(raw, list):
        raise SceneError(f"stages: must be an array of tables ([[stages]]), got {_show(raw)}")
    if not raw:
        raise SceneError("stages: at least one [[stages]] table is required")
    return tuple(_stage(f"stages.{i}", s) for i, s in enumerate(raw))


def _stage(where: str, raw: Any) -> Stage:
    if not isinstance(raw, dict):
        raise SceneError(f"{where}: must be a table, got {_show(raw)}")
    if "type" not in raw:
        raise SceneError(f"{where}.type: required (one of {', '.join(STAGE_TYPES)})")
    stype = raw["type"]
    if not isinstance(stype, str) or stype not in _STAGE_KEYS:
        raise SceneError(f"{where}.type: must be one of {', '.join(STAGE_TYPES)}, "
                         f"got {_show(stype)}")
    allowed = _STAGE_KEYS[stype]
    values: dict[str, Any] = {}
    for k, v in raw.items():
        if k == "type":
            continue
        if k not in _STAGE_CHECKS:
            _reject_unknown({k: v}, ("type",) + allowed, where)
        if k not in allowed:
            if k == "normal_stress" and stype == "shear_cvbc":
                raise SceneError(f"{where}.normal_stress: not allowed in a shear_cvbc stage "
                                 f"(h is fixed; use shear_cfbc for an applied normal stress)")
            if k == "damping" and stype in SHEAR_TYPES:
                raise SceneError(f"{where}.damping: not allowed in a {stype} stage "
                                 f"(background damping is off in measured stages)")
            raise SceneError(f"{where}.{k}: not a key of a {stype} stage "
                             f"(its keys: {', '.join(allowed)})")
        values[k] = _STAGE_CHECKS[k](f"{where}.{k}", v)

    if stype in SHEAR_TYPES:
        for group in (_DURATION_KEYS, _DRIVE_KEYS):
            got = [k for k in group if k in values]
            if len(got) != 1:
                extra = f", got {' and '.join(got)}" if got else ""
                raise SceneError(f"{where}: exactly one of {', '.join(group)} "
                                 f"is required{extra}")
        if stype == "shear_cfbc" and "normal_stress" not in values:
            raise SceneError(f"{where}.normal_stress: required in a shear_cfbc stage")
    return Stage(type=stype, **values)


# ----------------------------------------------------------------------------- TOML out

_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n",
            "\f": "\\f", "\r": "\\r"}


def _toml_str(s: str) -> str:
    out = []
    for ch in s:
        if ch in _ESCAPES:
            out.append(_ESCAPES[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(k: str) -> str:
    return k if _BARE_KEY.fullmatch(k) else _toml_str(k)


def _toml_value(v: Any) -> str:
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        # repr round-trips exactly and its forms (1e-05, inf, nan) are all valid TOML
        return repr(v)
    if isinstance(v, str):
        return _toml_str(v)
    if isinstance(v, (list, tuple)):
        return "[" + ", ".join(_toml_value(x) for x in v) + "]"
    if isinstance(v, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(x)}" for k, x in v.items()) + "}"
    raise TypeError(f"cannot write {type(v).__name__} as TOML")


def _is_table_array(v: Any) -> bool:
    return isinstance(v, list) and bool(v) and all(isinstance(x, dict) for x in v)


def _dumps(doc: dict, _prefix: str = "") -> str:
    """Minimal TOML writer: plain keys first, then [tables], then [[arrays of tables]]."""
    lines = []
    for k, v in doc.items():
        if not isinstance(v, dict) and not _is_table_array(v):
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
    blocks = ["\n".join(lines) + "\n"] if lines else []
    for k, v in doc.items():
        path = f"{_prefix}.{_toml_key(k)}" if _prefix else _toml_key(k)
        if isinstance(v, dict):
            blocks.append(f"[{path}]\n" + _dumps(v, path))
        elif _is_table_array(v):
            for item in v:
                blocks.append(f"[[{path}]]\n" + _dumps(item, path))
    return "\n".join(blocks)
