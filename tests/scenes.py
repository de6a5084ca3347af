"""Small scenes shared by the tests (fast: a few seconds each), and the comparison of
two runs."""
import numpy as np

from mpigran.io import open_run
from mpigran.scene import parse_scene


def sheared_layer(shear="shear_cvbc", n_side=16, steps=2000, mu=0.5, extra=""):
    """A dense layer compacted quickly then sheared fast, so that many grains migrate
    between strips and many contacts cross strip edges."""
    normal = "normal_stress = 1e-3\n" if shear == "shear_cfbc" else ""
    text = f"""
name = "sheared_{shear}"
[grains]
n_side = {n_side}
seed = 3
[contact]
mu = {mu}
[box]
solid_fraction = 0.84
[output]
series_every = 50
{extra}
[[stages]]
type = "compact"
speed = 0.2
[[stages]]
type = "{shear}"
velocity = 0.05
steps = {steps}
{normal}"""
    return parse_scene(text, ".")


def compacted_layer(name, nu, *, n_side=12, seed=2, contact="", grains="", compact="",
                    stages="", series_every=100):
    """A square box of n_side^2 generated grains at solid fraction nu: a compaction
    (with the keys in ``compact``), then the given stages."""
    return parse_scene(f"""
name = "{name}"
[grains]
n_side = {n_side}
seed = {seed}
{grains}
[contact]
{contact}
[box]
solid_fraction = {nu}
[output]
series_every = {series_every}
[[stages]]
type = "compact"
{compact}
{stages}
""", ".")


def write_scene(path, scene):
    path.write_text(scene.to_toml())
    return path


def assert_same_run(a, b, label=""):
    """Every /final array and every /series of run directories a and b bitwise equal
    (NaN equal to NaN: the audit columns of unaudited stages)."""
    ra, rb = open_run(a), open_run(b)
    for k in ra.final:
        assert np.array_equal(ra.final[k], rb.final[k]), (label, k)
    for k in ra.series:
        assert np.array_equal(ra.series[k], rb.series[k], equal_nan=True), (label, k)
