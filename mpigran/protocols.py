"""The paper's stages (SPEC §2, §7) as small objects the driver runs in order.

A stage configures the walls and the background damping when it starts, says how many
steps it may still take before its next decision, decides when it is over and reports
its results. Everything a stage needs to continue after a restart is in its
``progress`` dict, which goes into the checkpoint.
"""
import math

import numpy as np

from .engine import collision_time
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
    eps = 1e-5 (SPEC §2 wants G independent of eps).

    Each phase ends by SPEC §8's rule: the kinetic-energy test holds *and* the wall shear
    stress sigma = -F_x(top wall)/l has stopped drifting -- the range (max - min) of the
    readings taken at every output step over a trailing window of W steps is at most a
    tolerance -- or at ``max_steps`` steps of the phase (then not converged).

    - W: the period of the layer's slowest mode, the fundamental shear mode between held
      walls, T1 = 2 h sqrt(rho / G), rho = sum m / (l h); G is the running estimate
      |sigma - sigma0| / eps after the step and the confining stress N before it (G is
      not known yet; N < G in all but one jammed packing measured, G/N = 0.57-225, so
      the window is longer than T1 and the tolerance tighter than G's: conservative;
      docs/ACCURACY.md). W is at least
      ``WINDOW_TCOL`` collision times and at most max_steps / ``WINDOW_CAP`` steps, so that
      a packing with G -> 0 does not wait forever, and at least one output interval (two
      readings); ``drift_window`` (time, > 0) sets W.
    - the tolerance: ``drift_tolerance`` x |sigma - sigma0| after the step and
      ``drift_tolerance`` x eps N before it, never below ``drift_floor`` k_n eps (packings
      whose stress is ~0). ``drift_tolerance = 0`` turns the drift test off (the KE test
      alone, as relax).
    - ``G_err = (R_before + R_after) / eps`` from the two final window ranges R: each final
      reading lies within R of the limit it tends to -- within R/2 for a decaying
      oscillation whose period fits in the window, and within R for a non-oscillating
      exponential decay of time constant up to W / ln 2. ``converged = false`` (and a
      warning) when G_err > 1% of |G| (not tested when |G| < drift_floor k_n, a packing
      that carries no shear stress) or when a phase ended at max_steps.

    The readings of the window live in ``prog`` (the checkpoint), bounded to the longest
    window: max_steps / WINDOW_CAP steps of them."""

    WINDOW_TCOL = 20        # W >= 20 t_col
    WINDOW_CAP = 20         # W <= max_steps / 20 steps (25000 at the default max_steps)
    G_REL = 0.01            # converged: G_err <= 1% |G|

    def configure_walls(self, w):
        w.set_mode(0, K.HELD)
        w.set_mode(1, K.HELD)

    def start(self, sim, prog):
        super().start(sim, prog)
        self._measure_once(sim, prog)
        self._begin_phase(sim, prog, "before")

    def resume(self, sim, prog):
        super().resume(sim, prog)
        if "win" in prog:
            return
        # a checkpoint of the rule before SPEC §8 (KE test alone): the drift test starts
        # from here, and a before phase that is already over has no drift on record
        # (G_err unknown: converged = false)
        self._measure_once(sim, prog)
        prog["phase_step0"] = int(sim.engine.step)
        prog["last_read"] = -1
        prog["win"] = []
        if prog.get("phase") == "after":
            prog.setdefault("converged_before", False)
            prog.update(steps_before=int(prog["phase_start"]), drift_before=math.nan,
                        tolerance_before=math.nan, window_before=0, ke_before=math.nan)

    def _measure_once(self, sim, prog):
        g = sim.engine.grains
        mass = sim.world.exact_sum(g.C[:g.n_own, K.M])
        c = sim.scene.contact
        m_mean = mass / sim.n_grains
        tcol = collision_time(c.kn, c.gamma, 0.5 * m_mean)
        if tcol is None:                 # an overdamped contact: the undamped half period
            tcol = math.pi / math.sqrt(2.0 * c.kn / m_mean)
        prog["mass"] = float(mass)
        prog["tcol"] = float(tcol)

    def _begin_phase(self, sim, prog, phase):
        prog["phase"] = phase
        prog["phase_start"] = prog["steps"]
        prog["phase_step0"] = int(sim.engine.step)
        prog["last_read"] = -1
        prog["win"] = []                  # [step, sigma] readings of the trailing window

    # ---- the drift test -----------------------------------------------------------------
    def _sigma(self, sim):
        return float(-sim.engine.walls.state[1, K.WFX] / sim.length)

    def _confining(self, sim):
        return abs(float(sim.engine.walls.state[1, K.WFY] / sim.length))

    def _cap_steps(self):
        return max(1, self.spec.max_steps // self.WINDOW_CAP)

    def _keep_steps(self, sim):
        keep = max(self._cap_steps(), sim.scene.output.series_every)
        dw = self.spec.drift_window
        if dw:
            keep = max(keep, int(math.ceil(dw / sim.engine.dt)))
        return keep

    def _modulus_scale(self, sim, prog, sigma):
        """G's running estimate after the step; the proxy N before it."""
        if prog["phase"] == "after":
            return abs(sigma - prog["sigma0"]) / self.spec.eps
        return self._confining(sim)

    def _window_steps(self, sim, prog, g_scale):
        dt = sim.engine.dt
        every = sim.scene.output.series_every      # at least two readings
        if self.spec.drift_window:
            return max(int(math.ceil(self.spec.drift_window / dt)), every)
        w = sim.engine.walls
        h = w.h
        rho = prog["mass"] / (sim.length * h)
        g = max(g_scale, self.spec.drift_floor * sim.scene.contact.kn)
        t1 = 2.0 * h * math.sqrt(rho / g)
        t = max(t1, self.WINDOW_TCOL * prog["tcol"])
        return max(min(int(math.ceil(t / dt)), self._cap_steps()), every)

    def _tolerance(self, sim, prog, g_scale):
        eps = self.spec.eps
        floor = self.spec.drift_floor * sim.scene.contact.kn * eps
        return max(self.spec.drift_tolerance * g_scale * eps, floor)

    def _read(self, sim, prog, step):
        win = prog["win"]
        win.append([step, self._sigma(sim)])
        oldest = step - self._keep_steps(sim)
        k = 0
        while k < len(win) and win[k][0] < oldest:
            k += 1
        if k:
            del win[:k]
        prog["last_read"] = step

    def _drift(self, sim, prog, step):
        """(range over the window, window length in steps, phase long enough, tolerance)"""
        sigma = prog["win"][-1][1]
        g_scale = self._modulus_scale(sim, prog, sigma)
        n = self._window_steps(sim, prog, g_scale)
        vals = [s for t, s in prog["win"] if t >= step - n]
        rng = max(vals) - min(vals)
        full = step - prog["phase_step0"] >= n
        return rng, n, full, self._tolerance(sim, prog, g_scale)

    def finished(self, sim, prog):
        e = sim.engine
        step = int(e.step)
        in_phase = prog["steps"] - prog["phase_start"]
        limit = in_phase >= self.spec.max_steps
        # decisions only where a reading is taken: at output steps (and at the step
        # limit), once per step -- so a restart at any step decides as the run did
        if step == prog["last_read"] or not (limit or step % sim.scene.output.series_every == 0):
            return False
        self._read(sim, prog, step)
        if in_phase == 0:
            return False
        ke = _ke_per_grain(sim)
        ke_ok = ke < self.spec.ke_threshold
        rng, n, full, tol = self._drift(sim, prog, step)
        drift_ok = full and rng <= tol if self.spec.drift_tolerance > 0 else True
        if not ((ke_ok and drift_ok) or limit):
            return False
        ph = prog["phase"]
        prog[f"converged_{ph}"] = bool(ke_ok and drift_ok)
        prog[f"steps_{ph}"] = int(in_phase)
        prog[f"drift_{ph}"] = float(rng)
        prog[f"tolerance_{ph}"] = float(tol)
        prog[f"window_{ph}"] = int(n)
        prog[f"ke_{ph}"] = float(ke)
        if ph == "after":
            return True
        w = e.walls
        prog["sigma0"] = self._sigma(sim)
        yb = w.state[0, K.WY] + w.radius      # the bottom wall's inner tangent line
        e.affine_shear(self.spec.eps, yb)
        e.prime()
        self._begin_phase(sim, prog, "after")
        prog["last_read"] = step              # the step's reading is sigma0's
        prog["total"] = prog["steps"] + self.spec.max_steps
        return False

    def results(self, sim, prog, rows):
        eps = self.spec.eps
        out = {"steps": int(prog["steps"])}
        last = sim.measure_row()
        for k in ("Z", "Z_nr", "N", "sigma", "N_bottom", "sigma_bottom", "nu", "h",
                  "kinetic_energy"):
            out[k] = last[k]
        out["sigma0"] = prog["sigma0"]
        out["eps"] = eps
        G = (out["sigma"] - prog["sigma0"]) / eps
        g_err = (prog["drift_before"] + prog["drift_after"]) / eps
        out["G"] = G
        out["G_err"] = g_err
        for ph in ("before", "after"):
            for k in ("steps", "drift", "tolerance", "window", "converged"):
                out[f"{k}_{ph}"] = prog[f"{k}_{ph}"]
        floor = self.spec.drift_floor * sim.scene.contact.kn
        precise = abs(G) < floor or g_err <= self.G_REL * abs(G)
        converged = prog["converged_before"] and prog["converged_after"] and precise
        tag = f"warning: stage {self.index} ({self.spec.type})"
        for ph in ("before", "after"):
            if not prog[f"converged_{ph}"]:
                sim.log(f"{tag}: the {ph}-step phase stopped at max_steps "
                        f"{self.spec.max_steps} unsettled (KE per grain "
                        f"{prog[f'ke_{ph}']:.3g}, threshold {self.spec.ke_threshold:g}; sigma "
                        f"range {prog[f'drift_{ph}']:.3g} over {prog[f'window_{ph}']} steps, "
                        f"tolerance {prog[f'tolerance_{ph}']:.3g})")
        if not precise:
            hint = ("the drift test is off (drift_tolerance = 0)" if self.spec.drift_tolerance == 0
                    else "lower drift_tolerance or raise max_steps")
            sim.log(f"{tag}: G = {G:.6g} +- {g_err:.3g} (G_err above {self.G_REL:.0%} of |G|: "
                    f"the wall stress still drifts; {hint})")
        out["converged"] = bool(converged)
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
