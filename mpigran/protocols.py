"""The paper's stages (SPEC §2, §7) as small objects the driver runs in order.

A stage configures the walls and the background damping when it starts, says how many
steps it may still take before its next decision, decides when it is over and reports
its results. Everything a stage needs to continue after a restart is in its
``progress`` dict, which goes into the checkpoint.
"""
import math

import numpy as np

from .kernels import layout as K
from .kernels.measure import kinetic


def _ke_per_grain(sim):
    g = sim.engine.grains
    ke = sim.world.exact_sum(kinetic(g.G, g.C, g.n_own))
    return ke / sim.n_grains


class Stage:
    fixed_length = True

    def __init__(self, spec, index):
        self.spec = spec
        self.index = index

    def start(self, sim, prog):
        """Configure walls and damping; may store decisions in ``prog``."""

    def resume(self, sim, prog):
        """Re-apply the configuration after a restart (walls come from the checkpoint)."""
        sim.engine.set_damping(self.damping)

    @property
    def damping(self):
        return self.spec.damping or 0.0

    def remaining(self, sim, prog):
        return prog["total"] - prog["steps"]

    def before_chunk(self, sim, prog):
        """Called before each run of steps (chunks never cross a multiple of
        series_every, nor one of ``chunk_limit``)."""

    def chunk_limit(self, sim, prog):
        """At most this many steps in the next chunk (None: no limit of the stage's)."""
        return None

    def finished(self, sim, prog):
        return self.remaining(sim, prog) <= 0

    def results(self, sim, prog, rows):
        return {}


class Compact(Stage):
    """Top wall driven down at a capped speed until h = l, then held."""

    def start(self, sim, prog):
        e, w = sim.engine, sim.engine.walls
        e.set_damping(self.damping)
        gap = w.h - sim.length
        if gap <= 0:
            prog["total"] = 0
            w.set_mode(1, K.HELD)
            return
        n = max(1, math.ceil(gap / (self.spec.speed * e.dt)))
        if self.spec.max_steps is not None:
            n = min(n, self.spec.max_steps)
        # a speed that lands the wall on h = l after a whole number of steps
        w.set_mode(1, K.PRESCRIBED, vy=-gap / (n * e.dt))
        w.set_mode(0, K.HELD)
        prog["total"] = n

    def results(self, sim, prog, rows):
        w = sim.engine.walls
        w.set_mode(1, K.HELD)
        return {"h": w.h, "nu": sim.area / (sim.length * w.h)}


class Relax(Stage):
    """Walls fixed vertically, the top wall free in x (CVBC), until the kinetic energy per
    grain falls below the threshold or the step limit."""
    fixed_length = False

    def configure_walls(self, w):
        w.set_mode(0, K.HELD)
        w.set_mode(1, K.FREE_X)

    def start(self, sim, prog):
        self.configure_walls(sim.engine.walls)
        sim.engine.set_damping(self.damping)
        prog["total"] = self.spec.max_steps
        prog["converged"] = False

    def finished(self, sim, prog):
        if prog["steps"] > 0 and _ke_per_grain(sim) < self.spec.ke_threshold:
            prog["converged"] = True
            return True
        return prog["steps"] >= prog["total"]

    def remaining(self, sim, prog):
        # decide at every output step
        return min(prog["total"] - prog["steps"], sim.scene.output.series_every)

    def results(self, sim, prog, rows):
        if not prog["converged"]:
            sim.log(f"warning: stage {self.index} ({self.spec.type}) did not reach "
                    f"ke_threshold {self.spec.ke_threshold:g} in {prog['total']} steps")
        out = {"converged": bool(prog["converged"]), "steps": int(prog["steps"])}
        last = sim.measure_row()
        for k in ("Z", "Z_nr", "N", "sigma", "N_bottom", "sigma_bottom", "nu", "h",
                  "kinetic_energy"):
            out[k] = last[k]
        return out


class StepStrain(Relax):
    """G = delta(sigma) / eps from a homogeneous shear step x += eps (y - y_b) of grains and
    top wall. Both stresses come from relaxations under the same conditions, both walls
    held: first without the step (sigma0), then after it (sigma1). Measuring sigma0 at the
    end of a free-wall relaxation instead leaves a residual of the order of G eps at
    eps = 1e-5 (SPEC §2 wants G independent of eps)."""

    def configure_walls(self, w):
        w.set_mode(0, K.HELD)
        w.set_mode(1, K.HELD)

    def start(self, sim, prog):
        super().start(sim, prog)
        prog["phase"] = "before"
        prog["phase_start"] = 0

    def finished(self, sim, prog):
        steps = prog["steps"] - prog["phase_start"]
        converged = steps > 0 and _ke_per_grain(sim) < self.spec.ke_threshold
        if prog["phase"] == "before":
            if not (converged or steps >= self.spec.max_steps):
                return False
            e = sim.engine
            w = e.walls
            prog["converged_before"] = bool(converged)
            prog["sigma0"] = -w.state[1, K.WFX] / sim.length
            yb = w.state[0, K.WY] + w.radius      # the bottom wall's inner tangent line
            e.affine_shear(self.spec.eps, yb)
            e.prime()
            prog["phase"] = "after"
            prog["phase_start"] = prog["steps"]
            prog["total"] = prog["steps"] + self.spec.max_steps
            return False
        if converged:
            prog["converged"] = bool(prog["converged_before"])
            return True
        return prog["steps"] >= prog["total"]

    def results(self, sim, prog, rows):
        out = super().results(sim, prog, rows)
        out["sigma0"] = prog["sigma0"]
        out["G"] = (out["sigma"] - prog["sigma0"]) / self.spec.eps
        out["eps"] = self.spec.eps
        return out


class Shear(Stage):
    """Top wall moving at v in x with h fixed (CVBC) or under a normal stress (CFBC)."""

    def velocity(self, sim):
        key, v = self.spec.drive
        return v if key == "velocity" else v * sim.engine.walls.h

    def start(self, sim, prog):
        e, w = sim.engine, sim.engine.walls
        e.set_damping(0.0)
        v = self.velocity(sim)
        w.set_mode(0, K.HELD)
        if self.spec.type == "shear_cfbc":
            # starts with the wall at rest in y at the current h; with ramp_time, under
            # the stress the grains exert on it, going to the applied N
            n_target = self.spec.normal_stress
            n0 = float(w.state[1, K.WFY]) / e.L
            if self.spec.ramp_time > 0.0 and n0 > 0.0 and n0 != n_target:
                prog["ramp"] = [n0, int(e.step), max(1, int(round(self.spec.ramp_time / e.dt)))]
            w.set_mode(1, K.CFBC, vx=v, vy=0.0, normal_stress=n_target)
            self.before_chunk(sim, prog)
        else:
            w.set_mode(1, K.PRESCRIBED, vx=v)
        key, val = self.spec.duration
        if key == "steps":
            n = int(val)
        elif key == "time":
            n = int(round(val / e.dt))
        else:
            n = int(round(val * w.h / (v * e.dt)))
        prog["total"] = max(n, 0)
        prog["strain_origin"] = float(w.state[1, K.WOFF])
        prog["velocity"] = v

    def resume(self, sim, prog):
        sim.engine.set_damping(0.0)

    RAMP_BLOCKS = 200

    def _ramp_block(self, prog):
        n0, step0, nramp = prog["ramp"]
        return step0, nramp, max(1, nramp // self.RAMP_BLOCKS)

    def chunk_limit(self, sim, prog):
        """During the ramp, chunks end on the ramp's own grid of steps."""
        if "ramp" not in prog:
            return None
        step0, nramp, b = self._ramp_block(prog)
        k = sim.engine.step - step0
        return None if k >= nramp else b - k % b

    def before_chunk(self, sim, prog):
        """The CFBC ramp: the applied stress goes geometrically from the grains' stress
        at the start to N over ramp_time, in RAMP_BLOCKS steps of equal length that
        depend on the step alone (not on the output intervals), so that a restart
        applies the same stress at every step."""
        if "ramp" not in prog:
            return
        n0 = prog["ramp"][0]
        step0, nramp, b = self._ramp_block(prog)
        k = max(sim.engine.step - step0, 0)
        f = min((k // b) * b / nramp, 1.0)
        n = self.spec.normal_stress
        sim.engine.walls.state[1, K.WNSTRESS] = n0 * (n / n0) ** f if f < 1.0 else n

    def results(self, sim, prog, rows):
        """Steady-state means and standard deviations over the second half of the stage,
        with block-averaged standard errors (samples are correlated)."""
        out = {"velocity": prog["velocity"], "steps": int(prog["steps"])}
        if not rows:
            return out
        n = len(rows)
        tail = rows[n // 2:]
        for k in ("nu", "Z", "Z_nr", "N", "sigma", "N_bottom", "sigma_bottom", "h",
                  "kinetic_energy"):
            a = np.array([r[k] for r in tail], float)
            out[f"{k}_mean"] = float(a.mean())
            out[f"{k}_std"] = float(a.std())
            out[f"{k}_sem"] = block_sem(a)
        return out


def block_sem(a):
    """Standard error of the mean of a correlated series by block averaging: the plateau
    (here the largest) of the naive error over blocks of doubling length, keeping at
    least 4 blocks."""
    a = np.asarray(a, float)
    best = a.std() / math.sqrt(max(1, a.size - 1)) if a.size > 1 else 0.0
    b = a
    while b.size >= 8:
        b = 0.5 * (b[: b.size // 2 * 2: 2] + b[1: b.size // 2 * 2: 2])
        best = max(best, b.std() / math.sqrt(b.size - 1))
    return float(best)


STAGES = {"compact": Compact, "relax": Relax, "step_strain": StepStrain,
          "shear_cvbc": Shear, "shear_cfbc": Shear}


def make_stage(spec, index):
    return STAGES[spec.type](spec, index)
