"""``mpigran bench``: time the stepping loop of a scene's first stage, JIT warm-up and
set-up excluded."""
import time

from .domain import world as _world
from .protocols import make_stage
from .simulation import Simulation


def bench(scene, steps, warmup=50):
    w = _world()
    sim = Simulation.__new__(Simulation)
    # a Simulation without output files: only the state and the stage configuration
    sim.scene = scene
    sim.world = w
    sim.out_dir = None
    from .simulation import Progress
    sim.progress = Progress(False)
    sim._logf = None
    from .system import build_system
    sysm = build_system(scene)
    sim.length, sim.rmax, sim.y0 = sysm.length, sysm.rmax, sysm.y_origin
    sim.engine = sim._make_engine(sysm.grains, sysm.walls, sysm.length, sysm.rmax,
                                  sysm.y_origin, sysm.dt)
    sim.run_file = None
    sim.n_grains = int(w.int_sum([sim.engine.grains.n_own])[0])
    from .measure import grain_area
    sim.area = grain_area(sim.engine, w)
    sim.prog = {"started": True, "steps": 0}
    stage = make_stage(scene.stages[0], 0)
    stage.start(sim, sim.prog)
    e = sim.engine
    e.advance(warmup)           # compiles (or loads) every kernel
    w.barrier()
    r0 = e.rebuilds
    t0 = time.perf_counter()
    e.advance(steps)
    w.barrier()
    dt = w.max(time.perf_counter() - t0)
    if not w.root:
        return None
    return {"grains": sim.n_grains, "ranks": w.size, "steps": steps, "seconds": dt,
            "particle_steps_per_s": sim.n_grains * steps / dt,
            "rebuilds": e.rebuilds - r0, "frictional": e.frictional, "dt": e.dt,
            "scene": scene.name}
