"""Small scenes shared by the tests (fast: a few seconds each)."""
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


def write_scene(path, scene):
    path.write_text(scene.to_toml())
    return path
