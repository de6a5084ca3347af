"""The run driver: scene -> initial state -> stages -> run.h5, checkpoints, progress.

Rank 0 writes every file; the other ranks send it their grains sorted by id, so files
from runs on different rank counts compare directly.
"""
import json
import os
import shutil
import signal
import sys
import time

import numpy as np

from . import __version__
from .domain import world as _world, StripDomain
from .engine import Engine, SimulationError, collision_time, history_rows
from .io import InputError, RunFile, write_checkpoint, read_checkpoint, read_checkpoint_attrs
from .rows import redistribute, stream
from .kernels import layout as K
from .measure import series_row, grain_area
from .protocols import make_stage
from .scene import parse_scene, SceneError, audited
from .system import build_system
from .walls import Walls


class Progress:
    """A progress line on rank 0 when stderr is a terminal (stage, rate, ETA, nu, Z, N)."""

    def __init__(self, enabled):
        self.enabled = enabled and sys.stderr.isatty()
        self.t_last = 0.0

    def update(self, text, force=False):
        if not self.enabled:
            return
        now = time.monotonic()
        if force or now - self.t_last > 0.5:
            self.t_last = now
            sys.stderr.write("\r" + text[:150].ljust(150))
            sys.stderr.flush()

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


class Simulation:
    def __init__(self, scene, out_dir, world=None, progress=True, restart=None):
        self.scene = scene
        self.out_dir = str(out_dir)
        self.world = world or _world()
        self.progress = Progress(progress and self.world.root)
        self._logf = None
        self._stop_requested = False
        if restart is None:
            self._fresh()
        else:
            self._restart(restart)
        self.n_grains = int(self.world.int_sum(np.array([self.engine.grains.n_own]))[0])
        self.area = grain_area(self.engine, self.world)

    # ---- setup ---------------------------------------------------------------------
    def _domain(self, grains, length, rmax, skin, dom=None):
        """The strip decomposition and this rank's grains; ``dom``: a domain whose grains
        were already selected (a restart reads only its own)."""
        if self.world.size == 1:
            return grains, None
        if dom is not None:
            return grains, dom
        dom = StripDomain(self.world, length, rmax, skin)
        return dom.select_owned(grains), dom

    def _stage_audited(self, index):
        """Whether stage ``index`` runs with the energy audit (``[output] energy_audit``;
        by default the shear stages only: a static stage skips it)."""
        stages = self.scene.stages       # never empty (scene validation)
        return audited(self.scene.output.energy_audit,
                       stages[min(index, len(stages) - 1)].type)

    def _make_engine(self, grains, walls, length, rmax, y0, dt, history=None,
                     from_refs=False, prime=True, stage_index=0, dom=None):
        c = self.scene.contact
        grains, dom = self._domain(grains, length, rmax, self.scene.run.skin, dom)
        return Engine(grains, walls, length, c.kn, c.ks, c.gamma, c.mu, dt,
                      self.scene.run.skin, c.clamp_attraction, history=history,
                      domain=dom, rmax=rmax, y_origin=y0, from_refs=from_refs,
                      prime=prime, audit=self._stage_audited(stage_index))

    def _check_out_dir(self):
        """Before any work: the output directory must be creatable and writable, with
        room for a few checkpoints (a disk that fills hours into a run loses them)."""
        msg = None
        if self.world.root:
            out = os.path.abspath(self.out_dir)
            parent = out
            while not os.path.exists(parent):
                parent = os.path.dirname(parent)
            if not os.path.isdir(parent):
                msg = f"{parent} is a file, not a directory"
            elif not os.access(parent, os.W_OK | os.X_OK):
                msg = f"{parent} is not writable"
            else:
                g = self.scene.grains
                n = (g.count or 0) * self.scene.init.tile_x
                need = 10e6 + 4 * 400.0 * n      # ~400 bytes a grain per checkpoint
                free = shutil.disk_usage(parent).free
                if free < need:
                    msg = (f"only {free / 1e6:.0f} MB free on the disk of {parent}, "
                           f"{need / 1e6:.0f} MB needed for checkpoints")
        msg = self.world.bcast(msg)
        if msg:
            raise InputError(self.out_dir, f"cannot write the run there: {msg}")

    def _fresh(self):
        self._check_out_dir()
        sysm = build_system(self.scene)
        self.length = sysm.length
        self.rmax = sysm.rmax
        self.y0 = sysm.y_origin
        self.engine = self._make_engine(sysm.grains, sysm.walls, sysm.length, sysm.rmax,
                                        sysm.y_origin, sysm.dt)
        if not self.scene.init.soft_start:
            self._refuse_overlaps()
        self.stage_index = 0
        self.prog = {}
        self.stage_rows = []
        self.run_file = None
        if self.world.root:
            os.makedirs(self.out_dir, exist_ok=True)
            with open(os.path.join(self.out_dir, "scene.toml"), "w") as f:
                f.write(self.scene.to_toml())
            self.run_file = RunFile.create(os.path.join(self.out_dir, "run.h5"),
                                           self.scene.to_toml(), self.world.size, __version__)
            self._logf = open(os.path.join(self.out_dir, "log.txt"), "w")
        self.log(f"mpigran {__version__}: {self.scene.name}, {sysm.grains.n_own} grains, "
                 f"l = {sysm.length:.6g}, dt = {sysm.dt:.6g}, {self.world.size} rank(s)")
        c = self.scene.contact
        m_min = -float(self.world.max(-self.engine.grains.ccol(K.M).min(initial=np.inf)))
        if collision_time(c.kn, c.gamma, 0.5 * m_min) is None:
            self.log(f"warning: gamma = {c.gamma:g} is above critical damping for the "
                     f"lightest pair (2 sqrt(2 kn / m) = {2 * np.sqrt(2 * c.kn / m_min):.4g}): "
                     "contacts do not bounce, t_col and e_n = exp(-gamma t_col / 2) do not "
                     "apply, and dt was set from the stability limit")
        (ke, el) = self._energies0()
        self.audit_origin = (ke, el, 0.0)

    MAX_OVERLAP = 0.2

    def _refuse_overlaps(self):
        """An initial state whose worst overlap exceeds 20% of the smaller radius would
        start with forces far beyond any packing's (a wrong radius column, a state from
        another code's units): refused before anything is written, naming the pair."""
        from .kernels.measure import worst_overlap
        e = self.engine
        g, w = e.grains, e.walls
        q, a, b, isw = worst_overlap(g.G, g.n_own, e.pa, e.pb, e.wi, e.wk, w.gx, w.side,
                                     w.state, e.prm)
        ida = int(g.ids[a]) if a >= 0 else -1
        idb = int(w.ids[b] if isw else g.ids[b]) if b >= 0 else -1
        worst = max(self.world.gather((float(q), ida, idb, int(isw))) or [(0.0, -1, -1, 0)])
        q, ida, idb, isw = self.world.bcast(worst)
        if q > self.MAX_OVERLAP:
            what = "wall grain" if isw else "grain"
            raise SceneError(
                f"init.soft_start: grains overlap by up to {100 * q:.0f}% of the smaller "
                f"radius (grain {ida} and {what} {idb}; the limit is "
                f"{100 * self.MAX_OVERLAP:.0f}%): check the initial state, or set "
                "init.soft_start = true and relax it with damping first")

    def _energies0(self):
        from .measure import energies
        (ke, el, *_), _ = energies(self.engine, self.world)
        return ke, el

    def _restart(self, path):
        attrs = read_checkpoint_attrs(path)
        self.scene = parse_scene(attrs["scene"], os.path.dirname(os.path.abspath(path)),
                                 check_files=False)
        # on several ranks each reads only the grains of its strip and their histories:
        # a restart never holds the whole system on one rank
        dom = owned = None
        if self.world.size > 1:
            dom = StripDomain(self.world, float(attrs["length"]), float(attrs["rmax"]),
                              self.scene.run.skin)
            owned = lambda ids, C: dom.owner(C[:, K.XREF]) == dom.rank  # noqa: E731
        arrays, attrs = read_checkpoint(path, owned)
        g = arrays["grains"]
        n = g["ids"].size
        from .state import Grains
        grains = Grains(g["G"].copy(), g["C"].copy(), g["ids"].copy(), n)
        wa = arrays["walls"]
        walls = Walls(wa["gx"].copy(), wa["side"].copy(), wa["ids"].copy(), wa["start"].copy(),
                      wa["state"].copy(), float(attrs["wall_radius"]))
        self.length = float(attrs["length"])
        self.rmax = float(attrs["rmax"])
        self.y0 = float(attrs["y_origin"])
        h = arrays["history"]
        from .kernels.neighbors import KEY_SHIFT
        lo = np.minimum(h["i"], h["j"])
        hi = np.maximum(h["i"], h["j"])
        keys, first = np.unique(lo * KEY_SHIFT + hi, return_index=True)
        history = (keys, h["s"][first])
        F_by_id = g["F"]
        self.engine = self._make_engine(grains, walls, self.length, self.rmax, self.y0,
                                        float(attrs["dt"]), history=history,
                                        from_refs=True, prime=False,
                                        stage_index=int(attrs["stage_index"]),
                                        dom=dom)
        e = self.engine
        # forces of the checkpointed (synchronised) state, placed by id
        pos = np.searchsorted(g["ids"], e.grains.ids[:e.grains.n_own])
        e.F[:e.grains.n_own] = F_by_id[pos]
        e.step = int(attrs["step"])
        e.rebuilds = int(attrs["rebuilds"])
        e.prm[K.P_VISC] = float(attrs["damping"])
        self.stage_index = int(attrs["stage_index"])
        self.prog = json.loads(attrs["progress"])
        origin = json.loads(attrs["audit_origin"])
        # (kinetic, elastic, residual origin); checkpoints before session 3 hold two
        self.audit_origin = tuple(origin) + (0.0,) * (3 - len(origin))
        self.stage_rows = json.loads(attrs["stage_rows"])
        self.run_file = None
        if self.world.root:
            self.out_dir = os.path.dirname(os.path.abspath(path))
            self.run_file = RunFile.open_append(os.path.join(self.out_dir, "run.h5"))
            self.run_file.truncate_series(int(attrs["rows"]))
            self.run_file.truncate_snapshots(e.step)
            self._logf = open(os.path.join(self.out_dir, "log.txt"), "a")
        self.log(f"restart from {path} at step {e.step} on {self.world.size} rank(s)")

    # ---- output --------------------------------------------------------------------
    def log(self, msg):
        if not self.world.root:
            return
        if self._logf is not None:
            self._logf.write(msg + "\n")
            self._logf.flush()
        if msg.startswith("warning") or not self.progress.enabled:
            if msg.startswith("warning"):
                print(msg, file=sys.stderr)

    def _start_audit(self, index):
        """Switch the audit for a stage that starts. An audited stage after one that was
        not draws its balance from here: the residual of this moment (the losses the
        unaudited stage did not book) becomes the origin, kept in the checkpoint."""
        on = self._stage_audited(index)
        e = self.engine
        e.audit = on
        if on and index > 0 and not self._stage_audited(index - 1):
            ke0, el0, _ = self.audit_origin
            so = float(e.walls.state[1, K.WOFF])
            raw = series_row(e, self.world, index, so, (ke0, el0, 0.0), self.area)
            self.audit_origin = (ke0, el0, float(raw["audit_residual"]))

    def measure_row(self):
        e = self.engine
        so = self.prog.get("strain_origin", float(e.walls.state[1, K.WOFF]))
        return series_row(e, self.world, self.stage_index, so, self.audit_origin, self.area)

    def _write_row(self):
        row = self.measure_row()
        self._check_energy(row)
        self.stage_rows.append({k: row[k] for k in ("nu", "Z", "Z_nr", "N", "sigma",
                                                     "N_bottom", "sigma_bottom", "h",
                                                     "kinetic_energy")})
        if self.run_file is not None:
            self.run_file.append_series(row)
        return row

    def _check_energy(self, row):
        """Stop a run that creates energy: the grains' kinetic + elastic energy cannot
        exceed what the initial state and the walls' work supplied, less the losses
        booked (all of them are >= 0). Integration error is a few per cent of the work;
        an unstable integration (dt too large for the stiffest mode, or a stiff mode the
        stability estimate did not foresee) grows without bound and is caught here at
        the first output, with the numbers, before it produces garbage or a NaN."""
        ke0, el0, r0 = self.audit_origin
        now = row["energy_kinetic"] + row["energy_elastic"]
        work = row["work_walls"]
        losses = 0.0
        if self.engine.audit:
            # the losses booked, and those of unaudited stages before (the origin of the
            # balance, ``_start_audit``)
            losses = sum(row[k] for k in ("loss_damping", "loss_friction", "loss_viscous",
                                          "loss_opening"))
            losses += r0
        created = now - (ke0 + el0 + work - losses)
        scale = ke0 + el0 + abs(work) + losses
        n = max(1, getattr(self, "n_grains", 1))
        if created > 0.5 * scale + 1e-15 * n:
            self._fail(f"step {self.engine.step}: energy is being created — kinetic + "
                       f"elastic {now:.4g} against {ke0 + el0 + work:.4g} supplied by the "
                       f"initial state and the walls and {losses:.4g} lost: the "
                       f"integration is unstable; reduce run.dt (now {self.engine.dt:.4g})")

    def _rows(self, saved=None, contacts=False):
        """This rank's slice of the global id order (``rows.redistribute``) of the owned
        grains, their history copies and, with ``contacts``, the contacts: of the
        current state, or of one kept by ``Engine.saved_state``."""
        e = self.engine
        if saved is None:
            g = e.grains
            n = g.n_own
            ids, G, C, F = g.ids[:n], g.G[:n], g.C[:n], e.F[:n]
            hi, hj, hs = e.history_rows()
        else:
            n = saved["n_own"]
            ids, G, C, F = saved["ids"][:n], saved["G"], saved["C"], saved["F"]
            hi, hj, hs = history_rows(saved["ids"], n, saved["pa"], saved["pb"], saved["S"],
                                      saved["wi"], saved["wk"], saved["WS"], e.walls.ids)
        sets = {"grains": ({"ids": ids, "G": G, "C": C, "F": F}, ("ids",)),
                "hist": ({"i": hi, "j": hj, "s": hs}, ("i", "j"))}
        if contacts:
            from .measure import contact_forces
            ci, cj, fn, ft = contact_forces(e)
            sets["contacts"] = ({"contact_i": ci, "contact_j": cj, "fn": fn, "ft": ft},
                                ("contact_i", "contact_j"))
        return redistribute(self.world, ids, sets)

    @staticmethod
    def _grain_fields(gr):
        G = gr["G"]
        return {"id": gr["ids"], "x": G[:, K.X], "y": G[:, K.Y], "vx": G[:, K.VX],
                "vy": G[:, K.VY], "omega": G[:, K.W], "radius": G[:, K.R]}

    def _state_fields(self, final):
        """The datasets of a snapshot (or, ``final``, of /final with the histories), this
        rank's slice of them."""
        sl = self._rows(contacts=self.scene.output.contacts)
        fields = self._grain_fields(sl["grains"])
        if final:
            h = sl["hist"]
            fields.update({"history_i": h["i"], "history_j": h["j"], "history_s": h["s"]})
        if "contacts" in sl:
            fields.update(sl["contacts"])
        return fields

    def snapshot(self):
        rows = stream(self.world, self._state_fields(final=False))
        if self.run_file is not None:
            self.run_file.write_snapshot(self.engine.step, {"rows": rows})

    def write_final(self):
        rows = stream(self.world, self._state_fields(final=True))
        if self.run_file is None:
            return
        self.run_file.write_final({"rows": rows})
        w = self.engine.walls
        self.run_file.write_walls({"id": w.ids, "x": np.mod(w.gx + w.state[w.side, K.WOFF],
                                                            self.length),
                                   "y": w.state[w.side, K.WY], "side": w.side,
                                   "state": w.state, "length": np.array([self.length])})

    def checkpoint(self, good=None):
        """checkpoint.h5 of the current state, or of the last good one (``good``: what
        ``_keep_good`` kept at the last output that passed the checks)."""
        saved, meta = good if good is not None else (None, None)
        sl = self._rows(saved)
        gr, h = sl["grains"], sl["hist"]
        fields = {f"grains/{k}": gr[k] for k in ("ids", "G", "C", "F")}
        fields.update({f"history/{k}": h[k] for k in "ijs"})
        if meta is None:
            meta = self._meta()
        rows = stream(self.world, fields)
        if self.run_file is not None:
            self._write_checkpoint(rows, saved, meta)
        # every rank returns once the file is in place (a restart in the same job must
        # not read the previous one)
        self.world.barrier()

    def _write_checkpoint(self, rows, saved, meta):
        self.run_file.flush()
        e = self.engine
        w = e.walls
        wstate = w.state if saved is None else saved["walls"]
        arrays = {"rows": rows,
                  "walls": {"gx": w.gx, "side": w.side, "ids": w.ids, "start": w.start,
                            "state": wstate}}
        if not isinstance(meta["stage_rows"], str):
            rws, n = meta["stage_rows"]
            meta = {**meta, "stage_rows": json.dumps(rws[:n])}
        attrs = {"scene": self.scene.to_toml(),
                 "step": e.step if saved is None else saved["step"],
                 "rebuilds": e.rebuilds if saved is None else saved["rebuilds"],
                 "dt": e.dt, "damping": meta["damping"], "length": self.length,
                 "rmax": self.rmax, "y_origin": self.y0, "wall_radius": w.radius,
                 "stage_index": meta["stage_index"], "progress": meta["progress"],
                 "audit_origin": json.dumps(list(self.audit_origin)),
                 "stage_rows": meta["stage_rows"], "rows": meta["rows"],
                 "ranks": self.world.size}
        write_checkpoint(os.path.join(self.out_dir, "checkpoint.h5"), arrays, attrs)

    def _meta(self, lazy=False):
        """The run's progress for a checkpoint. ``lazy``: keep the stage's rows as (list,
        length) — the list only grows within a stage — instead of serialising them at
        every output, which would cost O(outputs^2) over a long stage."""
        rows = (self.stage_rows, len(self.stage_rows)) if lazy else json.dumps(self.stage_rows)
        return {"damping": float(self.engine.prm[K.P_VISC]), "stage_index": self.stage_index,
                "progress": json.dumps(self.prog), "stage_rows": rows,
                "rows": self.run_file.n_rows if self.run_file is not None else 0}

    def _keep_good(self):
        """At an output that passed the checks: keep a copy of this state (per rank,
        no communication) to checkpoint if a later check fails."""
        self._good = (self.engine.saved_state(), self._meta(lazy=True))

    def _fail(self, msg):
        """Stop the run: log, write the last good state as the checkpoint, raise."""
        self.log("error: " + msg)
        good = getattr(self, "_good", None)
        if good is not None:
            self.checkpoint(good)
            msg += f"; checkpoint.h5 holds the last good state (step {good[0]['step']})"
        raise SimulationError(msg)

    # ---- running -------------------------------------------------------------------
    def _show(self, stage, t0, steps0, row=None):
        e = self.engine
        rate = (e.step - steps0) / max(time.monotonic() - t0, 1e-9)
        total = self.prog.get("total") or 0
        left = max(total - self.prog.get("steps", 0), 0)
        eta = left / rate if rate > 0 else float("inf")
        txt = (f"stage {stage.index} {stage.spec.type}: step {e.step} "
               f"[{self.prog.get('steps', 0)}/{total}] {rate:,.0f} steps/s ETA {eta:,.0f}s")
        if row is not None:
            txt += f" nu={row['nu']:.4f} Z={row['Z']:.3f} N={row['N']:.3g}"
        self.progress.update(txt)

    def _next_chunk(self, stage):
        e = self.engine
        out = self.scene.output
        n = stage.remaining(self, self.prog)
        cap = stage.chunk_limit(self, self.prog)
        if cap is not None:
            n = min(n, cap)
        for every in (out.series_every, out.snapshot_every, out.checkpoint_every):
            if every:
                n = min(n, every - e.step % every)
        return max(int(n), 0)

    def check(self):
        """Stop at once, naming the step and the grains, if a grain was lost, has a
        non-finite state or has left the space between the walls (``_fail`` leaves the
        last good state in checkpoint.h5)."""
        from .kernels.measure import insane_grains
        e = self.engine
        g, st = e.grains, e.walls.state
        n_now = int(self.world.int_sum(np.array([g.n_own]))[0])
        if n_now != self.n_grains:
            # cannot happen by design (migration hands every grain over); checked anyway
            self._fail(f"step {e.step}: {self.n_grains - n_now} grain(s) lost between "
                       f"ranks ({n_now} owned, {self.n_grains} in the run)")
        idx, kind = insane_grains(g.G, g.n_own, st[0, K.WY], st[1, K.WY])
        bad = self.world.gather((g.ids[idx], kind))
        msg = None
        if self.world.root:
            ids = np.concatenate([b[0] for b in bad])
            kinds = np.concatenate([b[1] for b in bad])
            if ids.size:
                nonfinite = ids[kinds == 1]
                if nonfinite.size:
                    msg = (f"step {e.step}: non-finite position or velocity of grain(s) "
                           f"{sorted(nonfinite.tolist())[:10]} (unstable: reduce run.dt?)")
                else:
                    msg = (f"step {e.step}: grain(s) {sorted(ids.tolist())[:10]} left the "
                           "space between the walls (squeezed through a wall)")
        msg = self.world.bcast(msg)
        if msg:
            self._fail(msg)

    def _after_chunk(self, stage, t0, steps0):
        e = self.engine
        out = self.scene.output
        row = None
        if e.step % out.series_every == 0 or (out.checkpoint_every and
                                               e.step % out.checkpoint_every == 0):
            self.check()
        if e.step % out.series_every == 0:
            row = self._write_row()
        if out.snapshot_every and e.step % out.snapshot_every == 0:
            self.snapshot()
        if out.checkpoint_every and e.step % out.checkpoint_every == 0:
            self.checkpoint()
        if e.step % out.series_every == 0:
            self._keep_good()
        self._show(stage, t0, steps0, row)

    def run(self, until_step=None):
        """Run the remaining stages (or stop at ``until_step``, for tests of restarts)."""
        self._install_sigterm()
        t0, steps0 = time.monotonic(), self.engine.step
        if getattr(self, "_good", None) is None:
            self._keep_good()      # the initial (or restarted) state
        try:
            return self._run(until_step, t0, steps0)
        except SimulationError as err:
            # a stop raised by the engine (a grain outrunning the lists, a lost history):
            # every rank raises it together; leave the last good state behind
            if "holds the last good state" in str(err):
                raise
            self._fail(str(err))

    def _run(self, until_step, t0, steps0):
        try:
            while self.stage_index < len(self.scene.stages):
                spec = self.scene.stages[self.stage_index]
                stage = make_stage(spec, self.stage_index)
                if not self.prog.get("started"):
                    self.prog = {"started": True, "steps": 0}
                    self.stage_rows = []
                    stage.start(self, self.prog)
                    self._start_audit(self.stage_index)
                    self.log(f"stage {stage.index} {spec.type} starts at step "
                             f"{self.engine.step}")
                else:
                    stage.resume(self, self.prog)
                    self.engine.audit = self._stage_audited(self.stage_index)
                while not stage.finished(self, self.prog):
                    n = self._next_chunk(stage)
                    if until_step is not None:
                        n = min(n, until_step - self.engine.step)
                        if n <= 0:
                            self.checkpoint()
                            return False
                    stage.before_chunk(self, self.prog)
                    self.engine.advance(n)
                    self.prog["steps"] += n
                    _maybe_fail(self)
                    self._after_chunk(stage, t0, steps0)
                    if self.world.any(self._stop_requested):
                        self.log("SIGTERM: checkpoint written, stopping")
                        self.checkpoint()
                        return False
                res = stage.results(self, self.prog, self.stage_rows)
                if self.engine.step % self.scene.output.series_every != 0:
                    self._write_row()
                if self.run_file is not None:
                    self.run_file.write_results(stage.index, spec.type, res)
                self.log(f"stage {stage.index} {spec.type} done at step {self.engine.step}: "
                         + ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                                     for k, v in res.items()))
                self.stage_index += 1
                self.prog = {}
            self.write_final()
            self.checkpoint()
            return True
        finally:
            self.progress.close()

    def _install_sigterm(self):
        def handler(signum, frame):
            self._stop_requested = True
        try:
            signal.signal(signal.SIGTERM, handler)
        except ValueError:
            pass  # not the main thread

    def close(self):
        if self.run_file is not None:
            self.run_file.close()
            self.run_file = None
        if self._logf is not None:
            self._logf.close()
            self._logf = None


def _maybe_fail(sim):
    """Fault injection for the tests of job teardown: MPIGRAN_FAULT="rank:step" raises on
    that rank at the first output point at or after that step."""
    spec = os.environ.get("MPIGRAN_FAULT")
    if not spec:
        return
    rank, step = (int(v) for v in spec.split(":"))
    if sim.world.rank == rank and sim.engine.step >= step:
        raise RuntimeError(f"injected failure on rank {rank} at step {sim.engine.step}")
