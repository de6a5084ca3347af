"""What the paper's sweep drivers share: run points (one scene + overrides each) in a small
pool of serial runs, skip the finished ones, continue interrupted ones from their
checkpoint, then call ``mpigran.analysis.report``.

A point is finished when its run.h5 holds the result group of its last stage
(``/results/<i>_<type>``), so a killed sweep restarted with the same command redoes only
what is missing. A point being run holds ``driver.lock`` (host and pid) in its
directory, so two drivers on one sweep directory never run the same point at once; a
lock whose process is gone (same host) is taken over. Each run is serial (one rank); the pool runs ``--workers`` of them at
once as separate processes (``python -m mpigran run ... --quiet``), which inherit the
driver's niceness: start a sweep with ``nice -n 19`` on a shared machine.
"""
from __future__ import annotations

import argparse
import errno
import os
import socket
import subprocess
import sys
import time
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace

HERE = os.path.dirname(os.path.abspath(__file__))


@dataclass
class Point:
    """One run: ``scene`` (a path under jobs/paper) with ``--set`` overrides, into
    ``<root>/<name>``; ``done`` is the results group suffix that marks it finished."""

    name: str
    scene: str
    overrides: list = field(default_factory=list)
    done: str = "step_strain"

    def out(self, root):
        return os.path.join(root, self.name)

    def all_overrides(self):
        return [f'name="{self.name}"'] + list(self.overrides)


def finished(out_dir, done):
    """True when out_dir/run.h5 has a ``/results/<i>_<done>`` group."""
    if not os.path.isfile(os.path.join(out_dir, "run.h5")):
        return False
    from mpigran.io import open_run, InputError
    try:
        return any(k.partition("_")[2] == done for k in open_run(out_dir).results)
    except (InputError, OSError, KeyError, ValueError):
        return False


def _command(point, root):
    out = point.out(root)
    ckpt = os.path.join(out, "checkpoint.h5")
    cmd = [sys.executable, "-m", "mpigran", "run"]
    if os.path.isfile(ckpt) and os.path.isfile(os.path.join(out, "run.h5")):
        return cmd + ["--restart", ckpt, "--quiet"], "continued"
    cmd += [os.path.join(HERE, point.scene), "--out", out, "--quiet"]
    for o in point.all_overrides():
        cmd += ["--set", o]
    return cmd, "started"


def run_in_process(point, root):
    """Run one point in this process (one rank): what the tests use."""
    from mpigran.domain import self_world
    from mpigran.scene import load_scene
    from mpigran.simulation import Simulation
    scene = load_scene(os.path.join(HERE, point.scene), point.all_overrides())
    sim = Simulation(scene, point.out(root), world=self_world(), progress=False)
    try:
        sim.run()
    finally:
        sim.close()


LOCK = "driver.lock"


def _alive(pid):
    try:
        os.kill(pid, 0)
    except OSError as e:
        return e.errno == errno.EPERM
    return True


def claim(out):
    """Take out/driver.lock; False if a live driver holds it. A lock left by a process
    of this host that is gone is taken over; one of another host is respected."""
    path = os.path.join(out, LOCK)
    me = f"{socket.gethostname()} {os.getpid()}"
    for _ in range(2):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            try:
                host, pid = open(path).read().split()
                pid = int(pid)
            except (OSError, ValueError):
                host, pid = socket.gethostname(), -1     # unreadable: treat as stale
            if host != socket.gethostname() or (pid > 0 and _alive(pid)):
                return False
            try:
                os.unlink(path)
            except FileNotFoundError:
                pass
            continue
        with os.fdopen(fd, "w") as f:
            f.write(me)
        return True
    return False


def release(out):
    try:
        os.unlink(os.path.join(out, LOCK))
    except FileNotFoundError:
        pass


def _run_one(point, root, in_process):
    out = point.out(root)
    os.makedirs(out, exist_ok=True)
    if not claim(out):
        return point, "running in another driver, skipped", 0.0
    try:
        return _run_claimed(point, root, in_process)
    finally:
        release(out)


def _run_claimed(point, root, in_process):
    t0 = time.monotonic()
    out = point.out(root)
    # the to-do list is made once: another driver on the same directory may have
    # finished this point since
    if finished(out, point.done):
        return point, "finished meanwhile, skipped", 0.0
    if in_process:
        run_in_process(point, root)
        how = "in-process"
    else:
        cmd, how = _command(point, root)
        with open(os.path.join(out, "driver.err"), "w") as err:
            rc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=err).returncode
        if rc == 0 and how == "continued" and not finished(out, point.done):
            rc = -1
        # 143: stopped by SIGTERM after its checkpoint — keep it for the next sweep
        if rc not in (0, 143) and how == "continued":
            # a checkpoint of another scene or a damaged one: start the point afresh
            for f in ("checkpoint.h5", "run.h5"):
                try:
                    os.unlink(os.path.join(out, f))
                except OSError:
                    pass
            cmd, how = _command(point, root)
            with open(os.path.join(out, "driver.err"), "w") as err:
                rc = subprocess.run(cmd, stdout=subprocess.DEVNULL, stderr=err).returncode
        if rc != 0:
            with open(os.path.join(out, "driver.err")) as err:
                tail = err.read().strip().splitlines()[-1:] or [""]
            raise RuntimeError(f"{point.name}: mpigran run exited {rc}: {tail[0]}")
    return point, how, time.monotonic() - t0


def run_points(points, root, workers=2, in_process=False, log=print):
    """Run every unfinished point; returns (ran, skipped, failed) name lists."""
    os.makedirs(root, exist_ok=True)
    todo = [p for p in points if not finished(p.out(root), p.done)]
    skipped = [p.name for p in points if p not in todo]
    if skipped:
        log(f"{len(skipped)} of {len(points)} points already finished, skipped")
    ran, failed = [], []
    if in_process or workers <= 1:
        for k, p in enumerate(todo, 1):
            try:
                _, how, dt = _run_one(p, root, in_process)
                ran.append(p.name)
                log(f"[{k}/{len(todo)}] {p.name}: {how}, {dt:.0f} s")
            except Exception as e:  # one bad point must not lose the rest of a sweep
                failed.append(p.name)
                log(f"[{k}/{len(todo)}] {p.name}: FAILED {e}")
        return ran, skipped, failed
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(_run_one, p, root, False): p for p in todo}
        for k, fut in enumerate(as_completed(futs), 1):
            p = futs[fut]
            try:
                _, how, dt = fut.result()
                ran.append(p.name)
                log(f"[{k}/{len(todo)}] {p.name}: {how}, {dt:.0f} s")
            except Exception as e:
                failed.append(p.name)
                log(f"[{k}/{len(todo)}] {p.name}: FAILED {e}")
    return ran, skipped, failed


def common_args(description, default_out):
    ap = argparse.ArgumentParser(description=description)
    ap.add_argument("--out", default=default_out, help=f"sweep directory (default {default_out})")
    ap.add_argument("--reduced", action="store_true",
                    help="a few short points that finish in minutes (plumbing check)")
    ap.add_argument("--workers", type=int, default=2, help="runs at once (default 2)")
    ap.add_argument("--in-process", action="store_true",
                    help="run the points one after another in this process")
    ap.add_argument("--report", default=None,
                    help="report directory (default OUT/report)")
    ap.add_argument("--no-report", action="store_true", help="only run the points")
    ap.add_argument("--list", action="store_true", help="print the points and exit")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene override added to every point (repeatable), e.g. "
                         "--set grains.radius_min=0.25")
    return ap


def main_common(args, points):
    if args.extra:
        points = [replace(p, overrides=[*p.overrides, *args.extra]) for p in points]
    if args.list:
        for p in points:
            print(p.name, p.scene, " ".join(p.overrides))
        return 0
    t0 = time.monotonic()
    ran, skipped, failed = run_points(points, args.out, workers=args.workers,
                                      in_process=args.in_process)
    print(f"sweep: {len(ran)} ran, {len(skipped)} skipped, {len(failed)} failed "
          f"in {time.monotonic() - t0:.0f} s")
    if not args.no_report:
        from mpigran.analysis import report
        rep = args.report or os.path.join(args.out, "report")
        done = [p.out(args.out) for p in points if finished(p.out(args.out), p.done)]
        if done:
            res = report(done, rep)
            print(f"report: {len(res['figures'])} figures, {res['summary']}")
        else:
            print("report: no finished runs")
    return 1 if failed else 0


def fmt(x):
    """A short, filename-safe rendering of a number (0.805 -> 0.805, 1e-05 -> 1e-05)."""
    return f"{x:g}"
