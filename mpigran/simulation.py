"""The run driver: scene -> initial state -> stages -> run.h5, checkpoints, progress.

Rank 0 writes every file; the other ranks send it their grains sorted by id, so files
from runs on different rank counts compare directly.
"""
import json
import math
import os
import shutil
import signal
import socket
import sys
import time

import numpy as np

from . import __version__
from .domain import world as _world, StripDomain
from .engine import Engine, SimulationError, collision_time, history_rows
from .kernels.neighbors import master_skin_for
from .io import InputError, RunFile, write_checkpoint, read_checkpoint, read_checkpoint_attrs
from .io.live import SERIES, LiveSeries, duration, write_status
from .rows import redistribute, stream
from .kernels import layout as K
from .measure import series_row, grain_area
from .protocols import make_stage
from .scene import parse_scene, SceneError, audited
from .system import build_system
from .walls import Walls


class Progress:
    """Rank 0's progress. On a terminal, a bar redrawn in place (stage, rate, ETA, nu, Z,
    N); off a terminal (a batch job, ``> log 2>&1``), one plain line every ``every``
    seconds on stderr. The plain lines also go to log.txt (``log``), terminal or not,
    ``quiet`` or not: a batch log says what a long stage is doing."""

    def __init__(self, enabled, every=60.0, log=None):
        tty = sys.stderr.isatty()
        self.enabled = enabled and tty          # the bar
        self.lines = enabled and not tty        # plain lines on stderr
        self.every = float(every or 0.0)
        self.log = log
        self.t_bar = 0.0
        self.t_line = time.monotonic()

    def due(self):
        """Whether a plain line is due (the caller then builds the text)."""
        return self.every > 0 and time.monotonic() - self.t_line >= self.every

    def update(self, text, line=None):
        now = time.monotonic()
        if self.enabled and now - self.t_bar > 0.5:
            self.t_bar = now
            sys.stderr.write("\r" + text[:150].ljust(150))
            sys.stderr.flush()
        if line is not None:
            self.t_line = now
            stamped = time.strftime("%Y-%m-%d %H:%M:%S ") + line
            if self.log is not None:
                self.log(stamped, echo=False)
            if self.lines:
                print(stamped, file=sys.stderr, flush=True)

    def close(self):
        if self.enabled:
            sys.stderr.write("\n")


def _plain(value):
    """A JSON-able Python scalar of a row or result value."""
    if isinstance(value, (bool, np.bool_)):
        return bool(value)
    if isinstance(value, (int, np.integer)):
        return int(value)
    if isinstance(value, (float, np.floating)):
        return float(value)
    return value


class Simulation:
    HEARTBEAT = 5.0     # seconds between status.json updates (at most; at outputs)

    def __init__(self, scene, out_dir, world=None, progress=True, restart=None,
                 progress_every=60.0, echo_results=False):
        """``progress``: the bar (terminal) or plain lines every ``progress_every``
        seconds (off a terminal) on stderr; ``echo_results``: each stage's results in
        one line on stdout (the CLI's batch log)."""
        self.scene = scene
        self.out_dir = str(out_dir)
        self.world = world or _world()
        self.progress = Progress(progress and self.world.root, progress_every, self.log)
        self.echo_results = echo_results and self.world.root
        self._logf = None
        self._stop_requested = False
        self.live = None
        self.results_so_far = {}
        self._last_row = None
        self._last_checkpoint = None
        self._state, self._message = "starting", None
        self._t_wall0 = time.time()
        self._wall_before = 0.0                # wall seconds of earlier attempts (restarts)
        self._hb = (time.monotonic(), 0)       # (time, step) of the last heartbeat
        self._hb_interval = self.HEARTBEAT
        self._rate = float("nan")
        self.master_skin = None                # the two-level list's (``_fresh``)
        if restart is None:
            self._fresh()
        else:
            self._restart(restart)
        self.n_grains = int(self.world.int_sum(np.array([self.engine.grains.n_own]))[0])
        self.area = grain_area(self.engine, self.world)
        self._hb = (time.monotonic(), self.engine.step)
        self._provenance = None
        if self.world.root:
            from .domain import mpi_versions
            from .ledger import provenance
            self._provenance = provenance(mpi_versions())
        self._write_status("running")

    # ---- setup ---------------------------------------------------------------------
    def _domain(self, grains, length, rmax, skin, dom=None):
        """The strip decomposition and this rank's grains; ``dom``: a domain whose grains
        were already selected (a restart reads only its own)."""
        if self.world.size == 1:
            return grains, None
        if dom is not None:
            return grains, dom
        dom = StripDomain(self.world, length, rmax, skin, self.master_skin)
        return dom.select_owned(grains), dom

    def _stage_audited(self, index):
        """Whether stage ``index`` runs with the energy audit (``[output] energy_audit``;
        by default the shear stages only: a static stage skips it)."""
        stages = self.scene.stages       # never empty (scene validation)
        return audited(self.scene.output.energy_audit,
                       stages[min(index, len(stages) - 1)].type)

    def _make_engine(self, grains, walls, length, rmax, y0, dt, history=None,
                     from_refs=False, prime=True, stage_index=0, dom=None, master_refs=None):
        c = self.scene.contact
        grains, dom = self._domain(grains, length, rmax, self.scene.run.skin, dom)
        return Engine(grains, walls, length, c.kn, c.ks, c.gamma, c.mu, dt,
                      self.scene.run.skin, c.clamp_attraction, history=history,
                      domain=dom, rmax=rmax, y_origin=y0, from_refs=from_refs,
                      prime=prime, audit=self._stage_audited(stage_index),
                      master_skin=self.master_skin or 0.0, master_refs=master_refs)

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

    def _master_skin_of(self, sysm):
        """One or two neighbour lists for a fresh system (``neighbors.master_skin_for``):
        decided by the system alone, before the decomposition, so that every rank count
        runs the same lists."""
        try:
            return master_skin_for(self.scene.run.skin, sysm.grains.n_own, sysm.length,
                                   sysm.rmax)
        except ValueError as e:
            raise InputError("the environment's MPIGRAN_MASTER_SKIN", e) from None

    def _fresh(self):
        self._check_out_dir()
        sysm = build_system(self.scene)
        self.length = sysm.length
        self.rmax = sysm.rmax
        self.y0 = sysm.y_origin
        self.master_skin = self._master_skin_of(sysm)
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
        # the lists of the interrupted run (a checkpoint without the key: one list)
        self.master_skin = float(attrs.get("master_skin", 0.0)) or None
        dom = owned = None
        if self.world.size > 1:
            dom = StripDomain(self.world, float(attrs["length"]), float(attrs["rmax"]),
                              self.scene.run.skin, self.master_skin)
            # by the master references where the checkpoint has them (two-level list:
            # the strips of its master build, where no grain needs to move)
            two = self.master_skin is not None
            owned = lambda ids, C: dom.owner(  # noqa: E731
                C[:, K.NC] if two and C.shape[1] > K.NC else C[:, K.XREF]) == dom.rank
        arrays, attrs = read_checkpoint(path, owned)
        g = arrays["grains"]
        n = g["ids"].size
        from .state import Grains
        C = g["C"]
        master_refs = (C[:, K.NC:K.NC + 2].copy()
                       if self.master_skin is not None and C.shape[1] > K.NC else None)
        grains = Grains(g["G"].copy(), C[:, :K.NC].copy(), g["ids"].copy(), n)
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
                                        dom=dom, master_refs=master_refs)
        e = self.engine
        # forces of the checkpointed (synchronised) state, placed by id
        pos = np.searchsorted(g["ids"], e.grains.ids[:e.grains.n_own])
        e.put_force_rows(0, F_by_id[pos])
        e.step = int(attrs["step"])
        e.rebuilds = int(attrs["rebuilds"])
        # checkpoints before this key: the earlier attempts' time is not known
        self._wall_before = float(attrs.get("wall_s", 0.0))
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
            self.run_file.add_attempt(self.world.size)
            self.run_file.truncate_series(int(attrs["rows"]))
            self.run_file.truncate_snapshots(e.step)
            self.results_so_far = self.run_file.read_results(self.stage_index)
            if self.run_file.series_names:
                self.live = LiveSeries.from_rows(os.path.join(self.out_dir, SERIES),
                                                 self.run_file.series_arrays(),
                                                 self.run_file.n_rows)
            self._last_checkpoint = {"path": os.path.abspath(path), "step": e.step}
            self._logf = open(os.path.join(self.out_dir, "log.txt"), "a")
        self.log(f"restart from {path} at step {e.step} on {self.world.size} rank(s)")

    # ---- output --------------------------------------------------------------------
    def log(self, msg, echo=True):
        """A line in log.txt (rank 0); warnings also on stderr."""
        if not self.world.root:
            return
        if self._logf is not None:
            self._logf.write(msg + "\n")
            self._logf.flush()
        if echo and msg.startswith("warning"):
            print(msg, file=sys.stderr, flush=True)

    # ---- live status (SPEC §8: a run read while it runs) ------------------------------
    def _write_status(self, state, force=True):
        """Replace status.json (rank 0): what ``mpigran status`` and ``open_run`` read
        while the run runs, and its end state after."""
        if not self.world.root or self.run_file is None and state == "running":
            return
        e = self.engine
        stages = [sp.type for sp in self.scene.stages]
        prog = self.prog or {}
        ckpt = self._last_checkpoint
        restart = None
        if ckpt is not None:
            restart = f"mpigran run --restart {ckpt['path']}"
        status = {
            "format": "mpigran-status", "version": __version__, "state": state,
            "name": self.scene.name, "out_dir": os.path.abspath(self.out_dir),
            "host": socket.gethostname(), "pid": os.getpid(), "ranks": self.world.size,
            "grains": int(getattr(self, "n_grains", 0)), "started": self._t_wall0,
            "wall_before": self._wall_before,
            "heartbeat": time.time(), "heartbeat_interval": self._hb_interval,
            "step": int(e.step), "rows": int(self.live.rows) if self.live else 0,
            "stages": stages, "stage_index": int(self.stage_index),
            "stage_steps": int(prog.get("steps", 0)),
            "stage_total": int(prog.get("total") or 0),
            "stage_ends_on_criterion": bool(self.stage_index < len(stages) and
                                            stages[self.stage_index] in ("relax",
                                                                         "step_strain")),
            "rate": self._rate, "eta_s": self._eta(), "last_row": self._last_row,
            "results": self.results_so_far, "checkpoint": ckpt, "restart": restart,
            "message": self._message, "provenance": self._provenance,
        }
        write_status(self.out_dir, status)

    def _eta(self):
        prog = self.prog or {}
        left = max((prog.get("total") or 0) - prog.get("steps", 0), 0)
        return left / self._rate if self._rate > 0 else None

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
            if self.live is None:
                self.live = LiveSeries(
                    os.path.join(self.out_dir, SERIES), list(row),
                    ["i" if np.asarray(v).dtype.kind in "iub" else "f" for v in row.values()])
            self.live.append(row)
            self._last_row = {k: _plain(v) for k, v in row.items()}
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

    def contact_lag(self):
        """Steps between a snapshot and the earlier moment whose contacts it also keeps
        (``prev_contact_i, prev_contact_j``; SPEC §8: a load-bearing contact has lasted
        longer than 2 t_col): two of the longest collisions present (the heaviest grain
        against a wall), plus one step. 0 when the run keeps no contact snapshots."""
        out = self.scene.output
        if not (out.contacts and out.snapshot_every):
            return 0
        if not hasattr(self, "_lag"):
            c = self.scene.contact
            m_max = float(self.world.max(self.engine.grains.ccol(K.M).max(initial=0.0)))
            t_col = collision_time(c.kn, c.gamma, m_max) if m_max > 0 else None
            # an overdamped contact has no collision time: 100 steps, as t_col/50 x 2
            lag = 100 if t_col is None else math.ceil(2.0 * t_col / self.engine.dt) + 1
            self._lag = int(min(lag, out.snapshot_every - 1)) if out.snapshot_every > 1 else 0
        return self._lag

    def _record_prev_contacts(self):
        """At ``contact_lag`` steps before a snapshot: this rank's contact pairs, which
        the snapshot stores beside its own."""
        from .measure import contact_forces
        ci, cj, _, _ = contact_forces(self.engine)
        self._prev_contacts = (self.engine.step, ci.copy(), cj.copy())

    def _rows(self, saved=None, contacts=False, master=False):
        """This rank's slice of the global id order (``rows.redistribute``) of the owned
        grains, their history copies and, with ``contacts``, the contacts: of the
        current state, or of one kept by ``Engine.saved_state``."""
        e = self.engine
        if saved is None:
            g = e.grains
            n = g.n_own
            ids, G, C, F = g.ids[:n], g.G[:n], g.C[:n], e.force_rows(slice(0, n))
            hi, hj, hs = e.history_rows()
            mr = e.master_refs() if master else None
        else:
            n = saved["n_own"]
            ids, G, C, F = saved["ids"][:n], saved["G"], saved["C"], saved["F"]
            mr = saved.get("MR") if master else None
            hi, hj, hs = history_rows(saved["ids"], n, saved["pa"], saved["pb"], saved["S"],
                                      saved["wi"], saved["wk"], saved["WS"], e.walls.ids)
        if mr is not None:
            # a checkpoint of a two-level list: the master references after C's columns
            C = np.concatenate([C, mr], axis=1)
        sets = {"grains": ({"ids": ids, "G": G, "C": C, "F": F}, ("ids",)),
                "hist": ({"i": hi, "j": hj, "s": hs}, ("i", "j"))}
        if contacts:
            from .measure import contact_forces
            ci, cj, fn, ft = contact_forces(e)
            sets["contacts"] = ({"contact_i": ci, "contact_j": cj, "fn": fn, "ft": ft},
                                ("contact_i", "contact_j"))
            prev = getattr(self, "_prev_contacts", None)
            lag = self.contact_lag()
            # every rank decides alike: the record's step is the same on all
            if saved is None and lag and prev is not None and prev[0] == e.step - lag:
                sets["prev"] = ({"prev_contact_i": prev[1], "prev_contact_j": prev[2]},
                                ("prev_contact_i", "prev_contact_j"))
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
        if "prev" in sl and not final:
            fields.update(sl["prev"])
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
        sl = self._rows(saved, master=True)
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
                 "ranks": self.world.size,
                 # the two-level list's master skin (0: one list), for a bitwise restart
                 "master_skin": float(e.master_skin or 0.0),
                 # the run's wall time so far over every attempt (the ledger's wall_s)
                 "wall_s": self._wall_before + time.time() - self._t_wall0}
        path = os.path.join(self.out_dir, "checkpoint.h5")
        write_checkpoint(path, arrays, attrs)
        self._last_checkpoint = {"path": os.path.abspath(path), "step": int(attrs["step"])}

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
        """The bar, the plain progress line when due, and the heartbeat (rank 0)."""
        if not self.world.root:
            return
        e = self.engine
        now = time.monotonic()
        t_hb, step_hb = self._hb
        line_due = self.progress.due()
        if now - t_hb < self.HEARTBEAT and not line_due and not self.progress.enabled:
            return
        if e.step > step_hb and now > t_hb:
            self._rate = (e.step - step_hb) / (now - t_hb)
        elif not self._rate > 0:
            self._rate = (e.step - steps0) / max(now - t0, 1e-9)
        total = self.prog.get("total") or 0
        done = self.prog.get("steps", 0)
        eta = self._eta()
        eta = float("inf") if eta is None else eta
        txt = (f"stage {stage.index} {stage.spec.type}: step {e.step} "
               f"[{done}/{total}] {self._rate:,.0f} steps/s ETA {eta:,.0f}s")
        last = row or self._last_row
        if last is not None:
            txt += f" nu={last['nu']:.4f} Z={last['Z']:.3f} N={last['N']:.3g}"
        line = None
        if line_due:
            criterion = not stage.fixed_length
            pct = 100.0 * done / total if total else 100.0
            line = (f"progress: stage {stage.index + 1}/{len(self.scene.stages)} "
                    f"{stage.spec.type}: step {e.step:,} (stage {done:,} of "
                    f"{'at most ' if criterion else ''}{total:,}, {pct:.1f}%) "
                    f"{self._rate:,.0f} steps/s, "
                    f"{self._rate * self.n_grains / 1e6:.2f} M grain-steps/s, ETA "
                    f"{'<= ' if criterion else ''}{duration(eta)}")
            if last is not None:
                line += (f", nu={last['nu']:.4f} Z={last['Z']:.3f} N={last['N']:.3g} "
                         f"ke={last['kinetic_energy'] / max(self.n_grains, 1):.2e}/grain")
        self.progress.update(txt, line)
        if now - t_hb >= self.HEARTBEAT:
            self._hb_interval = max(self.HEARTBEAT, 0.5 * self._hb_interval + 0.5 * (now - t_hb))
            self._hb = (now, e.step)
            self._write_status("running")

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
        lag = self.contact_lag()
        if lag:
            # stop at the moment whose contacts the next snapshot keeps
            k = (-e.step - lag) % out.snapshot_every
            if k > 0:
                n = min(n, k)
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
        lag = self.contact_lag()
        if lag and (e.step + lag) % out.snapshot_every == 0:
            self._record_prev_contacts()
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
        self._state = "running"
        try:
            done = self._run_checked(until_step, t0, steps0)
        except BaseException as err:
            self._state = "failed"
            self._message = f"{type(err).__name__}: {err}"
            raise
        self._state = "finished" if done else "stopped"
        if not done:
            self._message = ("stopped by SIGTERM" if self._stop_requested else
                             f"stopped at step {self.engine.step}")
        return done

    def _run_checked(self, until_step, t0, steps0):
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
                self.results_so_far[f"{stage.index}_{spec.type}"] = {
                    k: _plain(v) for k, v in res.items()}
                summary = ", ".join(f"{k}={v:.6g}" if isinstance(v, float) else f"{k}={v}"
                                    for k, v in res.items())
                self.log(f"stage {stage.index} {spec.type} done at step {self.engine.step}: "
                         + summary)
                if self.echo_results:
                    print(f"{self.scene.name}: stage {stage.index} {spec.type} done at step "
                          f"{self.engine.step}: {summary}", flush=True)
                self.stage_index += 1
                self.prog = {}
                self._write_status("running")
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
        """Close run.h5, then record how the run ended in status.json (so a reader that
        sees it ended can open run.h5)."""
        had_file = self.run_file is not None
        if self.run_file is not None:
            self.run_file.close()
            self.run_file = None
        if self.live is not None:
            self.live.close()
        if had_file and self.world.root:
            state = self._state if self._state in ("finished", "stopped", "failed") \
                else "stopped" if self._state == "starting" else "failed"
            self._write_status(state)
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
