"""A small Python API for notebooks.

    import mpigran
    scene = mpigran.load_scene("jobs/paper/static_12x12.toml", ["box.solid_fraction=0.84"])
    run = mpigran.run(scene, "runs/nb")          # serial, in this process
    run.series["Z"], run.results["1_relax"]["N"], run.final["x"]
"""
import os

from .io import open_run
from .scene import load_scene, parse_scene


def run(scene, out=None, overrides=(), progress=False):
    """Run a scene (a Scene, a TOML path or TOML text) to the end in this process, on one
    rank, and return the opened run directory."""
    from .domain import self_world
    from .simulation import Simulation
    if isinstance(scene, (str, os.PathLike)):
        text = str(scene)
        if os.path.exists(text):
            scene = load_scene(text, overrides)
        else:
            scene = parse_scene(text, ".", overrides)
    elif overrides:
        scene = scene.with_overrides(overrides)
    out = out or os.path.join("runs", scene.name)
    sim = Simulation(scene, out, world=self_world(), progress=progress)
    try:
        sim.run()
    finally:
        sim.close()
    return open_run(out)


__all__ = ["load_scene", "parse_scene", "run", "open_run"]
