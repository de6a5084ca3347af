"""Scene-file contract (SPEC §5, §7): parsing, defaults, validation messages, overrides,
and the resolved-scene round trip."""

import copy
import math
import pickle

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from mpigran import scene as sc
from mpigran.scene import SceneError, Stage, load_scene, parse_scene

FULL = """
name = "full_scene-1.0"

[grains]
count = 144
radius_mean = 0.5
radius_std = 0.2
radius_min = 0.15
radius_max = 0.85
mass = 2
mass_model = "area"
seed = 7

[contact]
kn = 2.0
ks = 0.0
gamma = 0.5
mu = 0
clamp_attraction = true

[box]
solid_fraction = 0.8

[walls]
grain_diameter = 1.5
mass = 10.0

[run]
dt = 0.01
skin = 0.3

[init]
free_types = [1, 4]
bottom_wall_types = [2]
top_wall_types = [3, 5]

[output]
series_every = 10
snapshot_every = 1000
contacts = true
checkpoint_every = 5000

[[stages]]
type = "compact"
speed = 0.1
damping = 0.05
max_steps = 100000
normal_stress = 1e-3

[[stages]]
type = "relax"
damping = 0.01
ke_threshold = 1e-12
max_steps = 20000

[[stages]]
type = "step_strain"
strain = 1e-4
damping = 0.0

[[stages]]
type = "shear_cvbc"
velocity = 1e-3
strain = 2.0

[[stages]]
type = "shear_cfbc"
shear_rate = 1e-4
time = 500.5
normal_stress = 1e-5
"""

MINIMAL = """
name = "minimal"
[grains]
count = 576
[box]
solid_fraction = 0.8
[[stages]]
type = "compact"
[[stages]]
type = "shear_cvbc"
velocity = 1e-3
steps = 1000
"""


def parse(text, overrides=(), source_dir="."):
    return parse_scene(text, source_dir, overrides)


def error_of(text, overrides=(), source_dir="."):
    with pytest.raises(SceneError) as info:
        parse_scene(text, source_dir, overrides)
    msg = str(info.value)
    assert len(msg.splitlines()) == 1 and msg.strip() == msg
    return msg


# ----------------------------------------------------------------------------- valid scenes

def test_full_scene_values():
    s = parse(FULL)
    assert s.name == "full_scene-1.0"
    assert s.grains == sc.Grains(count=144, radius_std=0.2, radius_min=0.15, radius_max=0.85,
                                 mass=2.0, mass_model="area", seed=7)
    assert isinstance(s.grains.mass, float)  # ints are accepted where floats are expected
    assert s.contact == sc.Contact(kn=2.0, ks=0.0, gamma=0.5, mu=0.0, clamp_attraction=True)
    assert s.box == sc.Box(solid_fraction=0.8)
    assert s.walls == sc.Walls(grain_diameter=1.5, mass=10.0)
    assert s.run == sc.Run(dt=0.01, skin=0.3)
    assert s.init == sc.Init(None, (1, 4), (2,), (3, 5))
    assert s.output == sc.Output(10, 1000, True, 5000)
    assert [st_.type for st_ in s.stages] == list(sc.STAGE_TYPES)
    compact, relax, step, cvbc, cfbc = s.stages
    assert compact.normal_stress == 1e-3 and compact.speed == 0.1 and compact.max_steps == 100000
    assert relax.ke_threshold == 1e-12
    assert step.eps == 1e-4 and step.damping == 0.0 and step.max_steps == 500000
    assert cvbc.duration == ("strain", 2.0) and cvbc.drive == ("velocity", 1e-3)
    assert cvbc.damping == 0.0 and cvbc.normal_stress is None
    assert cfbc.duration == ("time", 500.5) and cfbc.drive == ("shear_rate", 1e-4)


def test_full_scene_round_trips():
    s = parse(FULL)
    text = s.to_toml()
    back = parse(text)
    assert back == s
    assert back.to_toml() == text


def test_step_strain_drift_keys_values_and_round_trip():
    s = parse(MINIMAL, ["stages.0.type=step_strain", "stages.0.drift_tolerance=0",
                        "stages.0.drift_window=250", "stages.0.drift_floor=1e-8"])
    step = s.stages[0]
    assert (step.drift_tolerance, step.drift_window, step.drift_floor) == (0.0, 250.0, 1e-8)
    assert all(isinstance(v, float) for v in (step.drift_tolerance, step.drift_window))
    text = s.to_toml()
    assert "drift_tolerance = 0.0" in text and "drift_window = 250.0" in text
    assert parse(text) == s
    # a resolved scene written before the keys existed reads back with their defaults
    old = text.replace("drift_tolerance = 0.0\n", "").replace("drift_window = 250.0\n", "")
    assert parse(old).stages[0].drift_tolerance == 1e-3
    assert parse(old).stages[0].drift_window == 0.0


def test_defaults_are_filled_in():
    s = parse(MINIMAL)
    assert s.grains == sc.Grains(count=576)
    assert (s.grains.radius_mean, s.grains.radius_std, s.grains.radius_min,
            s.grains.radius_max) == (0.5, 0.25, 0.1, 0.9)
    assert s.contact == sc.Contact(1.0, 0.5, 1.0, 0.5, False)
    assert s.walls == sc.Walls(1.0, None)
    assert s.run == sc.Run("auto", 0.2)
    assert s.init == sc.Init()
    assert s.output == sc.Output(100, 0, False, 0)
    compact, shear = s.stages
    assert (compact.speed, compact.damping, compact.max_steps, compact.normal_stress) == (
        0.05, 0.02, None, None)
    assert shear.damping == 0.0 and shear.steps == 1000
    assert Stage("relax") == Stage("relax", damping=0.02, ke_threshold=1e-14, max_steps=500000)
    assert Stage("step_strain").eps == 1e-5
    step = Stage("step_strain")
    assert (step.ke_threshold, step.drift_tolerance, step.drift_window, step.drift_floor) == (
        1e-14, 1e-3, 0.0, 1e-6)
    assert Stage("relax").drift_tolerance is None and Stage("shear_cvbc", steps=1).drift_floor is None
    text = s.to_toml()
    assert "radius_std = 0.25" in text and 'dt = "auto"' in text
    assert "mass = " not in text.split("[walls]")[1].split("[")[0]  # None is omitted
    assert parse(text) == s


def test_n_side_gives_count_and_round_trips():
    s = parse(MINIMAL.replace("count = 576", "n_side = 24"))
    assert s.grains.count == 576 and s.grains.n_side == 24
    assert parse(s.to_toml()) == s


def test_source_dir_does_not_affect_equality(tmp_path):
    s = parse(MINIMAL, source_dir=tmp_path)
    assert s.source_dir == tmp_path
    assert parse(s.to_toml(), source_dir="/") == s


def test_lammps_data_resolved_relative_to_scene_file(tmp_path):
    (tmp_path / "data").mkdir()
    (tmp_path / "data" / "state.data").write_text("LAMMPS data file\n")
    scene_file = tmp_path / "s.toml"
    scene_file.write_text('name = "fromdata"\n[init]\nlammps_data = "data/state.data"\n'
                          '[[stages]]\ntype = "relax"\n')
    s = load_scene(scene_file)
    assert s.init.lammps_data == str(tmp_path / "data" / "state.data")
    assert s.grains.count is None and s.box == sc.Box()
    # stored absolute, so the resolved scene reads back from anywhere
    assert parse(s.to_toml(), source_dir="/") == s


def test_lammps_data_errors(tmp_path):
    base = 'name = "d"\n[init]\nlammps_data = "nope.data"\n[[stages]]\ntype = "relax"\n'
    msg = error_of(base, source_dir=tmp_path)
    assert msg.startswith("init.lammps_data: no such file") and str(tmp_path) in msg
    assert parse_scene(base, tmp_path, check_files=False).init.lammps_data == str(
        tmp_path / "nope.data")
    (tmp_path / "nope.data").write_text("x")
    assert parse(base, source_dir=tmp_path).init.lammps_data == str(tmp_path / "nope.data")
    assert error_of(base + "[box]\nlength = 10\n", source_dir=tmp_path).startswith(
        "box.length: not allowed with init.lammps_data")
    assert error_of(base.replace('"nope.data"', "3"), source_dir=tmp_path).startswith(
        "init.lammps_data: must be a file path")
    assert error_of(base.replace('"nope.data"', '""'), source_dir=tmp_path).startswith(
        "init.lammps_data:")


# ----------------------------------------------------------------------------- rule table

# (overrides applied to MINIMAL, expected start of the message)
BAD = [
    # grains
    (["grains.count=-3"], "grains.count: must be a positive integer, got -3"),
    (["grains.count=0"], "grains.count: must be a positive integer"),
    (["grains.count=3.0"], "grains.count: must be a positive integer, got float 3.0"),
    (["grains.count=true"], "grains.count: must be a positive integer, got boolean true"),
    (['grains.count="12"'], 'grains.count: must be a positive integer, got string "12"'),
    (["grains.count=99999999999999999999"], "grains.count: must be a positive integer"),
    (["grains.n_side=3"], "grains: give exactly one of count, n_side"),
    (["grains.n_side=0"], "grains.n_side: must be a positive integer"),
    (["grains.radius_mean=0"], "grains.radius_mean: must be a positive number"),
    (["grains.radius_mean=1.0"], "grains.radius_mean: must lie strictly between"),
    (["grains.radius_min=0.5"], "grains.radius_mean: must lie strictly between"),
    (["grains.radius_max=0.4"], "grains.radius_mean: must lie strictly between"),
    (["grains.radius_min=-0.1"], "grains.radius_min: must be a positive number"),
    (["grains.radius_max=inf"], "grains.radius_max: must be a positive number, got inf"),
    (["grains.radius_std=-0.1"], "grains.radius_std: must be a non-negative number"),
    (["grains.mass=0"], "grains.mass: must be a positive number"),
    (["grains.mass_model=heavy"], 'grains.mass_model: must be one of "equal", "area"'),
    (["grains.seed=-1"], "grains.seed: must be a non-negative integer"),
    (["grains.sead=1"], "grains.sead: unknown key (did you mean seed?)"),
    (["grains=3"], "grains: must be a table"),
    # contact
    (["contact.mue=0.3"], "contact.mue: unknown key (did you mean mu?)"),
    (["contact.kn=0"], "contact.kn: must be a positive number"),
    (["contact.ks=-1"], "contact.ks: must be a non-negative number"),
    (["contact.gamma=-0.5"], "contact.gamma: must be a non-negative number"),
    (["contact.mu=nan"], "contact.mu: must be a non-negative number, got nan"),
    (["contact.mu=true"], "contact.mu: must be a non-negative number, got boolean true"),
    (["contact.clamp_attraction=1"], "contact.clamp_attraction: must be true or false"),
    # box
    (["box.length=10"], "box: exactly one of solid_fraction, length is required, not both"),
    (["box.solid_fraction=1.2"], "box.solid_fraction: must be a number between 0 and 1"),
    (["box.solid_fraction=0"], "box.solid_fraction: must be a number between 0 and 1"),
    (["box.length=-1"], "box.length: must be a positive number"),
    (["box.height=3"], "box.height: unknown key"),
    # walls
    (["walls.grain_diameter=0"], "walls.grain_diameter: must be a positive number"),
    (["walls.mass=0"], "walls.mass: must be a positive number"),
    (["walls.mass=-inf"], "walls.mass: must be a positive number, got -inf"),
    # run
    (["run.dt=fast"], 'run.dt: must be "auto" or a positive number, got string "fast"'),
    (["run.dt=0"], 'run.dt: must be "auto" or a positive number, got 0'),
    (["run.dt=false"], 'run.dt: must be "auto" or a positive number'),
    (["run.skin=0"], "run.skin: must be a positive number"),
    (["run.threads=4"], "run.threads: unknown key"),
    # init
    (["init.free_types=[]"], "init.free_types: must be a non-empty array"),
    (["init.free_types=1"], "init.free_types: must be a non-empty array"),
    (["init.free_types=[0]"], "init.free_types.0: must be a positive integer"),
    (["init.free_types=[1, 1]"], "init.free_types: lists an atom type twice"),
    (["init.top_wall_types=[2]"], "init.top_wall_types: atom type 2 is also in "
                                  "init.bottom_wall_types"),
    (["init.lammps_data=missing.data"], "init.lammps_data: no such file"),
    # output
    (["output.series_every=0"], "output.series_every: must be a positive integer"),
    (["output.snapshot_every=-1"], "output.snapshot_every: must be a non-negative integer"),
    (["output.contacts=yes"], "output.contacts: must be true or false"),
    (["output.energy_audit=sometimes"], "output.energy_audit: must be true, false or \"shear\""),
    (["output.checkpoint_every=1.5"], "output.checkpoint_every: must be a non-negative integer"),
    # name and top level
    (["name=bad name"], "name: must be a non-empty string"),
    (['name=""'], "name: must be a non-empty string"),
    (["name=3"], "name: must be a non-empty string"),
    (['name="a/b"'], "name: must be a non-empty string"),
    (["name=.."], "name: must not start with '.'"),
    (["name=" + "a" * 129], "name: must be at most 128 characters"),
    (["frobnicate=1"], "frobnicate: unknown key"),
    (["stages=[]"], "stages: at least one [[stages]] table is required"),
    (["stages=3"], "stages: must be an array of tables"),
    (["stages=[1]"], "stages.0: must be a table"),
    # stages
    (["stages.0={speed=0.1}"], "stages.0.type: required"),
    (["stages.0.type=shake"], "stages.0.type: must be one of compact, relax"),
    (["stages.0.type=3"], "stages.0.type: must be one of"),
    (["stages.0.velocity=1e-3"], "stages.0.velocity: not a key of a compact stage"),
    (["stages.0.spede=1"], "stages.0.spede: unknown key (did you mean speed?)"),
    (["stages.0.speed=0"], "stages.0.speed: must be a positive number"),
    (["stages.0.damping=-0.1"], "stages.0.damping: must be a non-negative number"),
    (["stages.0.max_steps=0"], "stages.0.max_steps: must be a positive integer"),
    (["stages.0.normal_stress=-1"], "stages.0.normal_stress: must be a positive number"),
    (["stages.0.steps=10"], "stages.0.steps: not a key of a compact stage"),
    (["stages.1.steps=nan"], "stages.1.steps: must be a positive integer, got float nan"),
    (["stages.1.time=5"], "stages.1: exactly one of steps, time, strain is required, "
                          "got steps and time"),
    (["stages.1.strain=1", "stages.1.time=5"], "stages.1: exactly one of steps, time, strain"),
    (["stages.1.shear_rate=1e-4"], "stages.1: exactly one of velocity, shear_rate is required, "
                                   "got velocity and shear_rate"),
    (["stages.1.normal_stress=1e-5"], "stages.1.normal_stress: not allowed in a shear_cvbc stage"),
    (["stages.1.type=shear_cfbc"], "stages.1.normal_stress: required in a shear_cfbc stage"),
    (["stages.1.type=shear_cfbc", "stages.1.normal_stress=0"],
     "stages.1.normal_stress: must be a positive number"),
    (["stages.1.damping=0.1"], "stages.1.damping: not allowed in a shear_cvbc stage"),
    (["stages.1.speed=0.1"], "stages.1.speed: not a key of a shear_cvbc stage"),
    (["stages.1.velocity=0"], "stages.1.velocity: must be a positive number"),
    (["stages.1.velocity=-1e-3"], "stages.1.velocity: must be a positive number"),
    (["stages.1.steps=-5"], "stages.1.steps: must be a positive integer"),
    (["stages.1.type=relax"], "stages.1.velocity: not a key of a relax stage"),
    (["stages.0.type=relax", "stages.0.ke_threshold=0"],
     "stages.0.ke_threshold: must be a positive number"),
    (["stages.0.type=relax", "stages.0.speed=1"], "stages.0.speed: not a key of a relax stage"),
    (["stages.0.type=step_strain", "stages.0.strain=-1e-5"],
     "stages.0.strain: must be a positive number"),
    (["stages.0.type=step_strain", "stages.0.steps=3"],
     "stages.0.steps: not a key of a step_strain stage"),
    # SPEC §8's end rule of the step strain
    (["stages.0.type=step_strain", "stages.0.drift_tolerance=-1e-3"],
     "stages.0.drift_tolerance: must be a non-negative number (0: no drift test)"),
    (["stages.0.type=step_strain", "stages.0.drift_tolerance=nan"],
     "stages.0.drift_tolerance: must be a non-negative number"),
    (["stages.0.type=step_strain", 'stages.0.drift_tolerance="tight"'],
     "stages.0.drift_tolerance: must be a non-negative number"),
    (["stages.0.type=step_strain", "stages.0.drift_window=-5"],
     "stages.0.drift_window: must be a non-negative time (0: automatic)"),
    (["stages.0.type=step_strain", "stages.0.drift_floor=0"],
     "stages.0.drift_floor: must be a positive number"),
    (["stages.0.type=step_strain", "stages.0.drift_tolerence=1e-3"],
     "stages.0.drift_tolerence: unknown key (did you mean drift_tolerance?)"),
    (["stages.0.type=relax", "stages.0.drift_tolerance=1e-3"],
     "stages.0.drift_tolerance: not a key of a relax stage"),
    (["stages.1.drift_window=100"], "stages.1.drift_window: not a key of a shear_cvbc stage"),
]


@pytest.mark.parametrize("overrides, expected", BAD, ids=[" ".join(o) for o, _ in BAD])
def test_rule_messages_name_the_key(overrides, expected, tmp_path):
    msg = error_of(MINIMAL, overrides, source_dir=tmp_path)
    assert msg.startswith(expected), msg


@pytest.mark.parametrize("drop, expected", [
    ("name", "name: required"),
    ("grains", "grains: exactly one of count, n_side is required"),
    ("box", "box: exactly one of solid_fraction, length is required"),
    ("stages", "stages: at least one [[stages]] table is required"),
])
def test_missing_sections(drop, expected):
    doc = sc.tomllib.loads(MINIMAL)
    del doc[drop]
    assert error_of(sc._dumps(doc)).startswith(expected)


def test_missing_durations_and_drive():
    doc = sc.tomllib.loads(MINIMAL)
    del doc["stages"][1]["steps"]
    assert error_of(sc._dumps(doc)) == "stages.1: exactly one of steps, time, strain is required"
    doc = sc.tomllib.loads(MINIMAL)
    del doc["stages"][1]["velocity"]
    assert error_of(sc._dumps(doc)) == "stages.1: exactly one of velocity, shear_rate is required"


def test_valid_variants_accepted():
    assert parse(MINIMAL, ["box.solid_fraction=0.9"]).box.solid_fraction == 0.9
    s = parse(MINIMAL.replace("solid_fraction = 0.8", "length = 24"))
    assert s.box == sc.Box(length=24.0) and isinstance(s.box.length, float)
    assert parse(MINIMAL, ["grains.radius_std=0"]).grains.radius_std == 0.0
    assert parse(MINIMAL, ["contact.mu=0", "contact.ks=0", "contact.gamma=0"]).contact.mu == 0.0
    assert parse(MINIMAL, ["stages.1.type=shear_cfbc", "stages.1.normal_stress=1e-6"]
                 ).stages[1].normal_stress == 1e-6


# ----------------------------------------------------------------------------- overrides

def test_overrides_including_stage_index():
    s = parse(MINIMAL, ["stages.1.velocity=1e-4", "grains.count=100", "contact.mu=0",
                        "run.dt=auto", 'name="renamed"', "output.contacts=true",
                        "init.free_types=[1, 7]"])
    assert s.stages[1].velocity == 1e-4 and s.stages[1].type == "shear_cvbc"
    assert s.grains.count == 100 and s.contact.mu == 0.0 and s.run.dt == "auto"
    assert s.name == "renamed" and s.output.contacts is True and s.init.free_types == (1, 7)
    assert parse(MINIMAL, [" run.dt = 0.02 "]).run.dt == 0.02
    assert parse(MINIMAL, "grains.count=9").grains.count == 9  # a lone string is one override


def test_overrides_apply_before_validation():
    broken = MINIMAL.replace("count = 576", "count = -3")
    error_of(broken)
    assert parse(broken, ["grains.count=10"]).grains.count == 10
    assert parse(MINIMAL, ["stages.1.velocity=-1", "stages.1.velocity=2e-3"]
                 ).stages[1].velocity == 2e-3  # later overrides win


def test_override_creates_missing_table(tmp_path):
    (tmp_path / "a.data").write_text("x")
    no_box = MINIMAL.replace("[box]\nsolid_fraction = 0.8\n", "")
    assert "[box]" not in no_box
    s = parse(no_box, ["init.lammps_data=a.data"], source_dir=tmp_path)
    assert s.init.lammps_data == str(tmp_path / "a.data") and s.grains.count == 576
    assert parse(MINIMAL, ["walls.mass=3"]).walls.mass == 3.0


@pytest.mark.parametrize("override, expected", [
    ("stages.7.x=1", "stages.7: no such stage (there are 2, counted from 0)"),
    ("stages.2=1", "stages.2: no such stage"),
    ("stages.-1.velocity=1", "stages.-1: stage index must be a non-negative integer"),
    ("stages.one.velocity=1", "stages.one: stage index must be a non-negative integer"),
    ("stages.\u00b2.velocity=1", "stages.\u00b2: stage index must be"),
    ("init.free_types.3=1", "init.free_types: must be a non-empty array"),
    ("name.x=1", "name.x: cannot set, name is a value, not a table"),
    ("grains.count.x=1", "grains.count.x: cannot set, grains.count is a value"),
    ("grains.count", "--set \"grains.count\": expected dotted.key=value"),
    ("=3", "--set"),
    ("grains..count=3", "--set"),
    ("contct.mu=0", "contct: unknown key (did you mean contact?)"),
    ("grains.count=", 'grains.count: must be a positive integer, got string ""'),
])
def test_bad_overrides(override, expected):
    assert error_of(MINIMAL, [override]).startswith(expected)


def test_override_into_array():
    assert parse(MINIMAL, ["init.free_types=[1, 4]", "init.free_types.1=5"]
                 ).init.free_types == (1, 5)
    assert error_of(MINIMAL, ["init.free_types=[1]", "init.free_types.3=1"]).startswith(
        "init.free_types.3: no such entry (there is 1, counted from 0)")


def test_override_on_scene_without_stages():
    doc = sc.tomllib.loads(MINIMAL)
    del doc["stages"]
    assert error_of(sc._dumps(doc), ["stages.0.type=relax"]).startswith(
        "stages.0: no such stage (there are 0")


def test_override_values_are_toml_or_bare_strings():
    v = sc._parse_value
    assert v("1e-4") == 1e-4 and v("true") is True and v('"text"') == "text"
    assert v("[1,2]") == [1, 2] and v("auto") == "auto" and v("12") == 12
    assert v("1\nx = 2") == "1\nx = 2"  # no key smuggling through a newline
    assert v(".5") == ".5"


def test_with_overrides():
    s = parse(FULL)
    t = s.with_overrides(["stages.3.velocity=5e-4"])
    assert t.stages[3].velocity == 5e-4 and t.stages[3].strain == 2.0
    assert t.stages[:3] == s.stages[:3] and t.grains == s.grains
    with pytest.raises(SceneError, match=r"^stages\.9: no such stage"):
        s.with_overrides(["stages.9.velocity=1"])


# ----------------------------------------------------------------------------- files

def test_load_scene_file_errors(tmp_path):
    with pytest.raises(SceneError, match=r"nope\.toml: no such scene file$"):
        load_scene(tmp_path / "nope.toml")
    with pytest.raises(SceneError, match="is a directory"):
        load_scene(tmp_path)
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\n[grains\ncount = 3\n')
    with pytest.raises(SceneError) as info:
        load_scene(bad)
    assert str(info.value).startswith(f"{bad}: invalid TOML:")
    assert len(str(info.value).splitlines()) == 1
    bad.write_bytes(b'name = "\xff"\n')
    with pytest.raises(SceneError, match="not UTF-8"):
        load_scene(bad)
    good = tmp_path / "good.toml"
    good.write_text(MINIMAL)
    assert load_scene(str(good), ["grains.count=4"]).grains.count == 4
    assert load_scene(good).source_dir == tmp_path


def test_scene_error_is_value_error_and_pickles():
    e = SceneError("grains.count: bad\nsecond line")
    assert isinstance(e, ValueError) and str(e) == "grains.count: bad second line"
    assert str(pickle.loads(pickle.dumps(e))) == str(e)


def test_emitter_escapes_strings():
    doc = {"s": 'a"b\\c\n\t\x00\x7f\u00e9', "k y": 1, "f": [1.5, -0.0, 1e300], "t": {"x": True}}
    assert sc.tomllib.loads(sc._dumps(doc)) == doc


# ----------------------------------------------------------------------------- hypothesis

BASE = sc.tomllib.loads(FULL)
TABLE_KEYS = {t: [k for k, _, _ in schema] for t, schema in sc._TABLES.items()}
NUMBER_KEYS = [("grains", k) for k in ("radius_mean", "radius_std", "radius_min", "radius_max",
                                       "mass")] + \
              [("contact", k) for k in ("kn", "ks", "gamma", "mu")] + \
              [("box", "solid_fraction"), ("box", "length"), ("walls", "grain_diameter"),
               ("walls", "mass"), ("run", "dt"), ("run", "skin")]
INT_KEYS = [("grains", "count"), ("grains", "n_side"), ("grains", "seed"),
            ("output", "series_every"), ("output", "snapshot_every"),
            ("output", "checkpoint_every")]
BOOL_KEYS = [("contact", "clamp_attraction"), ("output", "contacts")]
POSITIVE_INT_KEYS = [("grains", "count"), ("grains", "n_side"), ("output", "series_every")]
NONNEG_INT_KEYS = [("grains", "seed"), ("output", "snapshot_every"),
                   ("output", "checkpoint_every")]
POSITIVE_KEYS = [k for k in NUMBER_KEYS if k[1] not in ("radius_std", "ks", "gamma", "mu")]
# (stage index in FULL, key) for numeric stage keys
STAGE_NUMBER_KEYS = [(0, "speed"), (0, "damping"), (0, "normal_stress"), (1, "ke_threshold"),
                     (2, "strain"), (2, "drift_tolerance"), (2, "drift_window"),
                     (2, "drift_floor"), (3, "velocity"), (3, "strain"), (4, "shear_rate"),
                     (4, "time"), (4, "normal_stress")]
STAGE_INT_KEYS = [(0, "max_steps"), (1, "max_steps")]

scalars = st.one_of(st.text(max_size=8), st.booleans(), st.integers(), st.floats(),
                    st.lists(st.integers(), max_size=3),
                    st.dictionaries(st.text(max_size=4), st.integers(), max_size=2))
not_numbers = scalars.filter(lambda v: isinstance(v, bool) or not isinstance(v, (int, float)))
not_ints = scalars.filter(lambda v: isinstance(v, bool) or not isinstance(v, int))
not_bools = scalars.filter(lambda v: not isinstance(v, bool))
non_finite = st.sampled_from([math.nan, math.inf, -math.inf])


def _put(doc, where, value):
    if isinstance(where[0], int):
        doc["stages"][where[0]][where[1]] = value
        return f"stages.{where[0]}.{where[1]}"
    doc.setdefault(where[0], {})[where[1]] = value
    return f"{where[0]}.{where[1]}"


@st.composite
def one_defect(draw):
    """FULL with exactly one defect, and the key its message must start with."""
    doc = copy.deepcopy(BASE)
    kind = draw(st.sampled_from(["type", "int_type", "bool_type", "negative", "non_finite",
                                 "missing", "durations", "drives", "unknown", "foreign",
                                 "name", "stage_type"]))
    if kind == "type":
        where = draw(st.sampled_from(NUMBER_KEYS + STAGE_NUMBER_KEYS))
        value = draw(not_numbers.filter(lambda v: v != "auto"))
        return doc, _put(doc, where, value)
    if kind == "int_type":
        return doc, _put(doc, draw(st.sampled_from(INT_KEYS + STAGE_INT_KEYS)), draw(not_ints))
    if kind == "bool_type":
        return doc, _put(doc, draw(st.sampled_from(BOOL_KEYS)), draw(not_bools))
    if kind == "negative":
        choice = draw(st.sampled_from(["pos_int", "nonneg_int", "pos", "stage"]))
        if choice == "pos_int":
            return doc, _put(doc, draw(st.sampled_from(POSITIVE_INT_KEYS)),
                             draw(st.integers(max_value=0)))
        if choice == "nonneg_int":
            return doc, _put(doc, draw(st.sampled_from(NONNEG_INT_KEYS)),
                             draw(st.integers(max_value=-1)))
        if choice == "pos":
            return doc, _put(doc, draw(st.sampled_from(POSITIVE_KEYS)),
                             draw(st.floats(max_value=0.0) | st.integers(max_value=0)))
        return doc, _put(doc, draw(st.sampled_from(STAGE_NUMBER_KEYS)),
                         draw(st.floats(max_value=-1e-300) | st.integers(max_value=-1)))
    if kind == "non_finite":
        return doc, _put(doc, draw(st.sampled_from(NUMBER_KEYS + STAGE_NUMBER_KEYS)),
                         draw(non_finite))
    if kind == "missing":
        section = draw(st.sampled_from(["name", "grains", "box", "stages"]))
        del doc[section]
        return doc, section
    if kind in ("durations", "drives"):
        i = draw(st.sampled_from([3, 4]))
        group = ("steps", "time", "strain") if kind == "durations" else ("velocity", "shear_rate")
        for k in group:
            doc["stages"][i].pop(k, None)
        keep = draw(st.lists(st.sampled_from(group), unique=True).filter(lambda g: len(g) != 1))
        for k in keep:
            doc["stages"][i][k] = 100 if k == "steps" else 0.5
        return doc, f"stages.{i}"
    if kind == "unknown":
        table = draw(st.sampled_from(list(TABLE_KEYS) + ["stages", ""]))
        key = draw(st.text(min_size=1, max_size=10))
        if table == "":
            if key in sc._TOP_KEYS:
                key += "_x"
            doc[key] = 1
            return doc, ""
        if table == "stages":
            if key in sc._STAGE_CHECKS or key == "type":
                key += "_x"
            doc["stages"][0][key] = 1
            return doc, "stages.0."
        if key in TABLE_KEYS[table]:
            key += "_x"
        doc[table][key] = 1
        return doc, f"{table}."
    if kind == "foreign":
        i = draw(st.sampled_from(range(5)))
        stype = doc["stages"][i]["type"]
        key = draw(st.sampled_from([k for k in sc._STAGE_CHECKS
                                    if k not in sc._STAGE_KEYS[stype]]))
        doc["stages"][i][key] = 1
        return doc, f"stages.{i}.{key}"
    if kind == "name":
        doc["name"] = draw(scalars.filter(
            lambda v: not (isinstance(v, str) and sc._NAME.fullmatch(v) and v[0] != ".")))
        return doc, "name"
    i = draw(st.sampled_from(range(5)))
    doc["stages"][i]["type"] = draw(scalars.filter(lambda v: v not in sc.STAGE_TYPES))
    return doc, f"stages.{i}.type"


@settings(max_examples=200, deadline=None)
@given(one_defect())
def test_hypothesis_single_defect_names_its_key(case):
    doc, key = case
    msg = error_of(sc._dumps(doc))
    assert msg.startswith(key), (key, msg)


@settings(max_examples=60, deadline=None)
@given(st.lists(one_defect(), min_size=2, max_size=4))
def test_hypothesis_several_defects_still_one_line_error(cases):
    doc = copy.deepcopy(BASE)
    for defect, _ in cases:  # merge: keys present in the defect override, missing ones drop
        for k in list(doc):
            if k not in defect:
                del doc[k]
        doc.update(defect)
    error_of(sc._dumps(doc))


@st.composite
def valid_doc(draw):
    pos = st.floats(min_value=1e-6, max_value=1e6, allow_subnormal=False)
    frac = st.floats(min_value=0.01, max_value=0.99)
    rmin, rmean, rmax = sorted(draw(st.lists(st.floats(0.01, 2.0), min_size=3, max_size=3,
                                             unique=True)))
    grains = {"radius_min": rmin, "radius_mean": rmean, "radius_max": rmax,
              "radius_std": draw(st.floats(0, 1)), "mass": draw(pos),
              "mass_model": draw(st.sampled_from(["equal", "area"])),
              "seed": draw(st.integers(0, 2**40))}
    grains[draw(st.sampled_from(["count", "n_side"]))] = draw(st.integers(1, 10**4))
    box = draw(st.sampled_from([{"solid_fraction": draw(frac)}, {"length": draw(pos)}]))
    doc = {"name": draw(st.from_regex(r"[A-Za-z0-9_][A-Za-z0-9_.\-]{0,20}", fullmatch=True)),
           "grains": grains, "box": box,
           "contact": {"kn": draw(pos), "mu": draw(st.floats(0, 10)),
                       "clamp_attraction": draw(st.booleans())},
           "run": {"dt": draw(st.sampled_from(["auto"]) | pos)},
           "output": {"series_every": draw(st.integers(1, 1000))}}
    if draw(st.booleans()):
        doc["walls"] = {"mass": draw(pos)}
    stages = []
    for stype in draw(st.lists(st.sampled_from(sc.STAGE_TYPES), min_size=1, max_size=4)):
        stage = {"type": stype}
        if stype in sc.SHEAR_TYPES:
            dur = draw(st.sampled_from(["steps", "time", "strain"]))
            stage[dur] = draw(st.integers(1, 10**6)) if dur == "steps" else draw(pos)
            stage[draw(st.sampled_from(["velocity", "shear_rate"]))] = draw(pos)
            if stype == "shear_cfbc":
                stage["normal_stress"] = draw(pos)
        else:
            for k in sc._STAGE_KEYS[stype]:
                if draw(st.booleans()):
                    stage[k] = draw(st.integers(1, 10**6)) if k == "max_steps" else draw(pos)
        stages.append(stage)
    doc["stages"] = stages
    return doc


@settings(max_examples=80, deadline=None)
@given(valid_doc())
def test_hypothesis_valid_scenes_round_trip(doc):
    s = parse(sc._dumps(doc))
    text = s.to_toml()
    assert parse(text) == s and parse(text).to_toml() == text


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.text(max_size=200))
def test_hypothesis_garbage_text_gives_scene_error_only(text):
    try:
        parse(text)
    except SceneError as e:
        assert len(str(e).splitlines()) == 1


@settings(max_examples=200, deadline=None)
@given(st.lists(st.text(max_size=30) | st.builds(
    lambda k, v: f"{k}={v}",
    st.sampled_from(["grains.count", "stages.0.speed", "stages.1", "stages.3.x", "box",
                     "contact.mu", "run.dt", "init.free_types", "name", "stages"]),
    st.text(max_size=12)), max_size=3))
def test_hypothesis_random_overrides_give_scene_error_only(overrides):
    try:
        parse(MINIMAL, overrides)
    except SceneError as e:
        assert len(str(e).splitlines()) == 1
