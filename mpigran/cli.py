"""Command line: ``mpigran run | status | bench | export | report``.

User errors (a bad scene, an unreadable file, an impossible setting) end the program with
one line on stderr and exit status 2, before anything is written. Any other failure on
any rank ends the whole MPI job at once.
"""
import argparse
import json
import os
import sys
import time
import traceback

from .scene import SceneError


def _parser():
    p = argparse.ArgumentParser(prog="mpigran", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True)
    r = sub.add_parser("run", help="run a scene (serial, or under mpiexec -n P)")
    r.add_argument("scene", nargs="?", help="scene file (TOML)")
    r.add_argument("--out", help="output directory (default runs/<name>)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE",
                   help="override a scene key, e.g. stages.1.velocity=1e-4")
    r.add_argument("--restart", metavar="CHECKPOINT", help="continue from a checkpoint.h5")
    r.add_argument("--quiet", action="store_true",
                   help="no progress bar or progress lines on stderr (log.txt keeps them)")
    r.add_argument("--progress-every", type=float, default=60.0, metavar="SECONDS",
                   help="off a terminal: a plain progress line every SECONDS on stderr "
                        "and in log.txt (default 60; 0: none)")
    rr = sub.add_parser("rerun", help="run a results-ledger point again and compare "
                                      "its results bit for bit")
    rr.add_argument("point", metavar="POINT.json")
    rr.add_argument("--out", help="output directory (default runs/rerun/<name>)")
    rr.add_argument("--quiet", action="store_true")
    st = sub.add_parser("status", help="what a run is doing, or how it ended (works "
                                       "while it runs, from any host)")
    st.add_argument("dirs", nargs="+", metavar="DIR")
    st.add_argument("--json", action="store_true", help="print status.json with the verdict")
    b = sub.add_parser("bench", help="time the stepping loop of a scene's first stage")
    b.add_argument("scene")
    b.add_argument("--steps", type=int, default=2000)
    b.add_argument("--warmup", type=int, default=50)
    b.add_argument("--set", action="append", default=[], metavar="KEY=VALUE")
    b.add_argument("--json", action="store_true", help="print one JSON object")
    e = sub.add_parser("export", help="write a run's snapshots for OVITO, or its final "
                                      "state as a LAMMPS data file")
    e.add_argument("dir")
    e.add_argument("--format", choices=("xyz", "lammps-dump", "lammps-data"), default="xyz")
    e.add_argument("--out", help="output file (default DIR/traj.xyz, DIR/traj.dump or "
                                 "DIR/final.data)")
    rep = sub.add_parser("report", help="figures and tables from run directories")
    rep.add_argument("dirs", nargs="+")
    rep.add_argument("--out", default="report")
    return p


class UserError(Exception):
    pass


def _load(path, overrides):
    from .scene import load_scene
    return load_scene(path, overrides)


def cmd_run(args):
    from .simulation import Simulation
    if args.restart:
        if args.scene or args.set:
            raise UserError("run --restart takes no scene file and no --set")
        sim = Simulation(None, None, progress=not args.quiet, restart=args.restart,
                         progress_every=args.progress_every, echo_results=True)
    else:
        if not args.scene:
            raise UserError("run: a scene file is required")
        scene = _load(args.scene, args.set)
        out = args.out or os.path.join("runs", scene.name)
        sim = Simulation(scene, out, progress=not args.quiet,
                         progress_every=args.progress_every, echo_results=True)
    try:
        finished = sim.run()
    finally:
        sim.close()
    if not finished:
        # stopped by SIGTERM after writing its checkpoint: not a finished run (128 + 15,
        # what a shell reports for a job ended by SIGTERM), so that a batch system or a
        # sweep driver knows to continue it with --restart (said once, by rank 0: the
        # others hold no run directory)
        if sim.world.root:
            print(f"mpigran: stopped by SIGTERM at step {sim.engine.step}; continue with "
                  f"mpigran run --restart {os.path.join(sim.out_dir, 'checkpoint.h5')}",
                  file=sys.stderr)
        return 143
    return 0


def cmd_rerun(args):
    """Run a ledger point's scene as it stands (any rank count) and compare every
    result with the ledger's: exit 0 when all are bitwise equal, 1 otherwise."""
    from .ledger import read_point, compare_results, record
    from .scene import parse_scene
    from .simulation import Simulation
    rec = read_point(args.point)
    if rec is None:
        raise UserError(f"{args.point}: not a ledger point file (docs/data/<study>/*.json)")
    scene = parse_scene(rec["scene"], os.path.dirname(os.path.abspath(args.point)))
    out = args.out or os.path.join("runs", "rerun", scene.name)
    sim = Simulation(scene, out, progress=not args.quiet)
    try:
        finished = sim.run()
    finally:
        sim.close()
    if not finished:
        return 143
    if not sim.world.root:
        return 0
    new = record(out)
    diff = compare_results(rec["results"], new["results"])
    same = {k: rec.get(k) == new.get(k) for k in ("commit", "cpu", "libraries", "ranks")}
    print(f"ledger {args.point}: {rec.get('ranks')} rank(s), commit {rec.get('commit')}, "
          f"{rec.get('cpu')}")
    print(f"rerun  {out}: {new.get('ranks')} rank(s), commit {new.get('commit')}, "
          f"{new.get('cpu')}" + ("" if all(same.values()) else "  (differs in: " +
                                 ", ".join(k for k, v in same.items() if not v) + ")"))
    if not diff:
        n = sum(len(r) for r in rec["results"].values())
        print(f"identical: all {n} result values of {len(rec['results'])} stages, bit for bit")
        return 0
    print(f"{len(diff)} result value(s) differ:")
    for name, k, a, b in diff[:40]:
        print(f"  {name}.{k}: ledger {a!r}, rerun {b!r}")
    return 1


def cmd_status(args):
    """One block per run directory; exit 0 when every run is running or finished, else
    the code of the worst (3 stopped, 4 failed, 5 dead)."""
    from .status import describe, EXIT
    from .io.live import read_status, verdict
    code = 0
    for d in args.dirs:
        if not os.path.isdir(d):
            raise UserError(f"{d}: no such run directory")
        if args.json:
            st = read_status(d) or {}
            state = verdict(st) if st else None
            print(json.dumps({**st, "verdict": state}))
        else:
            text, state = describe(d)
            print(text)
        code = max(code, EXIT.get(state, 0))
    return code


def cmd_bench(args):
    from .bench import bench
    scene = _load(args.scene, args.set)
    res = bench(scene, args.steps, args.warmup)
    if res is None:
        return 0
    if args.json:
        print(json.dumps(res))
    else:
        for k, v in res.items():
            print(f"{k:>22s}  {v}")
    return 0


def cmd_export(args):
    from .io import open_run, write_xyz, write_lammps_dump
    run = open_run(args.dir)
    walls = run.walls
    if not walls:
        raise UserError(f"{args.dir}: the run has no /walls (did it finish?)")
    length = float(walls["length"][0])
    ylo, yhi = float(walls["y"].min()), float(walls["y"].max())

    def frames():
        for s in run.snapshots:
            yield s, length, ylo, yhi, run.snapshot(s)
        if run.final:
            yield int(run.series["step"][-1]), length, ylo, yhi, run.final

    if args.format == "lammps-data":
        return _export_lammps_data(args, run)
    ext = "xyz" if args.format == "xyz" else "dump"
    out = args.out or os.path.join(args.dir, f"traj.{ext}")
    writer = write_xyz if args.format == "xyz" else write_lammps_dump
    n = _writing(out, writer, out, frames())
    print(f"wrote {n} frames to {out}")
    return 0


def _writing(out, writer, *args, **kw):
    """Run an export writer; an output path that cannot be written is a one-line error
    (and a file left half-written by a failure is removed)."""
    try:
        return writer(*args, **kw)
    except OSError as e:
        if os.path.isfile(out):
            os.unlink(out)
        raise UserError(f"{out}: cannot write ({e.strerror or e})") from None


def _export_lammps_data(args, run):
    """The final state (free grains and both walls, with velocities) as a LAMMPS data
    file that ``[init] lammps_data`` and LAMMPS's read_data both read."""
    from .io import write_lammps_data
    from .kernels import layout as K
    from .scene import parse_scene
    from .state import grain_masses
    if not run.final:
        raise UserError(f"{args.dir}: the run has no /final (did it finish?)")
    scene = parse_scene(run.scene_text, args.dir, check_files=False)
    w = run.walls
    side = w["side"]
    walls = {"id": w["id"], "x": w["x"], "y": w["y"], "side": side,
             "vx": w["state"][side, K.WVX], "vy": w["state"][side, K.WVY]}
    f = run.final
    masses = grain_masses(f["radius"], scene.grains.mass, scene.grains.mass_model)
    out = args.out or os.path.join(args.dir, "final.data")
    n = _writing(out, write_lammps_data, out, f, walls, float(w["length"][0]),
                 scene.walls.grain_diameter, masses, scene.grains.mass,
                 title=f"mpigran {scene.name}: final state of {args.dir}")
    print(f"wrote {n} atoms to {out}")
    return 0


def cmd_report(args):
    from .analysis import report
    try:
        report(args.dirs, args.out)
    except OSError as e:
        raise UserError(f"{e.filename or args.out}: {e.strerror or e}") from None
    return 0


def _warm_cache_once():
    """Under MPI, one rank compiles the kernels into numba's cache while the others wait,
    so that ranks never race on writing the cache. All ranks normally share one cache
    directory (``mpigran.kernel_cache_dir()``, named by the kernel sources); a rank that
    fell back to another has it warmed by the first rank that uses it (per node for a
    directory under the temporary directory, which is usually node-local)."""
    from . import kernel_cache_dir
    from .domain import world
    w = world()
    if w.size > 1:
        import socket
        import tempfile
        d = kernel_cache_dir()
        tmp = os.path.join(os.path.realpath(tempfile.gettempdir()), "")
        key = (socket.gethostname(), d) if os.path.realpath(d).startswith(tmp) else d
        keys = w.allgather(key)
        if keys.index(key) == w.rank:
            from .warm import warm
            warm()
        w.barrier()


def main(argv=None):
    args = _parser().parse_args(argv)
    if args.command in ("run", "rerun", "bench"):
        _warm_cache_once()
    from .io import InputError
    from .engine import SimulationError
    from .domain import DecompositionError
    handlers = {"run": cmd_run, "rerun": cmd_rerun, "status": cmd_status, "bench": cmd_bench,
                "export": cmd_export, "report": cmd_report}
    try:
        return handlers[args.command](args)
    except (SceneError, InputError, UserError, DecompositionError) as e:
        # every rank meets the same bad input; one line from rank 0 is enough
        if _rank() == 0:
            print(f"mpigran: error: {e}", file=sys.stderr)
        return 2
    except SimulationError as e:
        print(f"mpigran: run stopped: {e}", file=sys.stderr)
        _abort_others(3)
        return 3
    except KeyboardInterrupt:
        return 130
    except Exception:
        traceback.print_exc()
        _abort_others(1)
        return 1


def _rank():
    if "mpi4py" not in sys.modules:
        return 0
    from .domain import world
    return world().rank


def _abort_others(code):
    """A failure on one rank ends the whole job promptly (no hang in a collective)."""
    if "mpi4py" in sys.modules:
        from .domain import world
        w = world()
        if w.size > 1:
            # let the launcher forward this rank's message before the abort tears the
            # job down (without the pause the traceback was sometimes lost)
            sys.stderr.flush()
            sys.stdout.flush()
            time.sleep(0.5)
            w.abort(code)
