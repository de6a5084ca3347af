"""What the paper's sweep drivers share: run points (one scene + overrides each) in a small
pool of serial runs, or one point per call (``--point K``, a Slurm array task), skip the
finished ones, continue interrupted ones from their checkpoint, then call
``mpigran.analysis.report`` (``--report-only``: only that).

A point is finished when its run.h5 holds the result group of its last stage
(``/results/<i>_<type>``), so a killed sweep restarted with the same command redoes only
what is missing. Each run is serial (one rank); the pool runs ``--workers`` of them at once
as separate processes (``python -m mpigran run ...``), which inherit the driver's niceness:
start a sweep with ``nice -n 19`` on a shared machine. A run's stdout and stderr are
appended to ``driver.log`` in the point's directory, each attempt headed by a line with the
date, the host and the command. SIGTERM to the driver is passed on to its runs, which
write their checkpoint and stop; the driver then exits 143.

A point being run holds ``driver.lock`` in its directory, a small JSON (host, pid, start
and heartbeat times, the Slurm job ids if any) whose heartbeat the holder refreshes every
``HEARTBEAT_EVERY`` seconds, so two drivers on one sweep directory never run the same
point at once. Another driver takes a lock over when its holder is a process of this host
that is gone, when its heartbeat is older than ``--stale-after`` seconds (default 300), when
it belongs to the same Slurm job or array task at another restart count (a requeued task),
or when ``squeue`` reports its Slurm job as not running; otherwise it skips the point.
Taking over is race-free: whoever changes an existing lock (a claimant replacing a stale
one, the holder's heartbeat, its release) first creates, with O_EXCL, a file named after
that lock's token, so of two claimants only one replaces it, and a heartbeat never writes
back a lock taken over meanwhile.

A point longer than a machine's stay (``--park``, with a ledger): when SIGTERM stops it,
its checkpoint and run.h5 are kept gzipped in ``docs/data/parked/<study>/<point>/`` with
``parked.json`` (scene hash, protocol, the run's commit, step, host, date), to be
committed; a driver elsewhere whose run directory has no checkpoint of the point as far
on starts from that copy when the scene, the protocol and the mpigran package (its git
tree) are the run's (a continuation on other code would mix two codes' bits), and the
copy is deleted when the point's ledger file is written; a copy is only replaced by one
further on. ``--park-stopped`` parks the points already stopped (under their locks).
"""
from __future__ import annotations

import argparse
import datetime
import errno
import gzip
import hashlib
import json
import os
import shlex
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field, replace

HERE = os.path.dirname(os.path.abspath(__file__))

LOCK = "driver.lock"
LOG = "driver.log"
HEARTBEAT_EVERY = 30.0       # seconds between heartbeats of a running point's lock
STALE_AFTER = 300.0          # a heartbeat older than this: the holder is gone
SQUEUE_TIMEOUT = 10.0        # seconds: squeue never holds a driver up longer
SLURM_KEYS = ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID",
              "SLURM_RESTART_COUNT")
# squeue states in which a job's processes may still be running
SLURM_ALIVE = {"RUNNING", "COMPLETING", "CONFIGURING", "SUSPENDED", "STOPPED", "SIGNALING",
               "STAGE_OUT", "RESIZING", "RESV_DEL_HOLD"}
EXIT_STOPPED = 143           # 128 + SIGTERM, as mpigran run
EXIT_HELD = 75               # --point: the point is being run by another driver (EX_TEMPFAIL)
HELD = "running in another driver, skipped"
REPO = os.path.dirname(os.path.dirname(HERE))
LEDGERS = os.path.join(REPO, "docs", "data")


@dataclass
class Launch:
    """How each point runs: ``ranks`` MPI ranks through ``launcher`` (default: the
    mpiexec beside this Python, the project's own), and where its ledger file goes
    (``ledger``: a directory, docs/data/<study>; None: no ledger)."""

    ranks: int = 1
    launcher: str | None = None
    ledger: str | None = None
    park: bool = False

    def prefix(self):
        if self.ranks <= 1 and not self.launcher:
            return []
        launcher = self.launcher or os.path.join(os.path.dirname(sys.executable), "mpiexec")
        return shlex.split(launcher) + ["-n", str(self.ranks)]


LAUNCH = Launch()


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

    def scene_text(self):
        """The resolved scene the point runs (what its ledger file's hash is of)."""
        from mpigran.scene import load_scene
        return load_scene(os.path.join(HERE, self.scene), self.all_overrides()).to_toml()

    def ledger_file(self, ledger_dir):
        return os.path.join(ledger_dir, f"{self.name}.json")


class Stopped(Exception):
    """A run stopped by SIGTERM (its checkpoint kept for the next attempt)."""


def in_ledger(point, ledger_dir=None):
    """True when the point's ledger file holds its scene under today's protocol."""
    ledger_dir = ledger_dir or LAUNCH.ledger
    if not ledger_dir:
        return False
    from mpigran import ledger
    return ledger.matches(point.ledger_file(ledger_dir), point.scene_text())


def point_done(point, root):
    """Finished: in the ledger (any machine, any earlier session), or in its run
    directory here (then its ledger file is written if it is missing)."""
    if in_ledger(point):
        _drop_parked(point)      # finished elsewhere: its parked copy is spent
        return True
    if finished(point.out(root), point.done):
        record_point(point, root)
        return True
    return False


def record_point(point, root):
    """Write the point's ledger file from its finished run directory (if a ledger is
    kept and the file does not already hold this scene and protocol)."""
    if not LAUNCH.ledger or in_ledger(point):
        return
    from mpigran import ledger
    study = os.path.basename(os.path.normpath(LAUNCH.ledger))
    ledger.write_point(point.ledger_file(LAUNCH.ledger), ledger.record(point.out(root), study))
    _drop_parked(point)


# ---------------------------------------------------------------- parked points
PARK_FILES = ("checkpoint.h5", "run.h5")
PARK_META = "parked.json"


def parked_dir(point):
    """Where a stopped point's copy waits for another machine: docs/data/parked/<study>/
    <point> beside the ledger directory docs/data/<study> (None without a ledger)."""
    if not LAUNCH.ledger:
        return None
    led = os.path.normpath(LAUNCH.ledger)
    return os.path.join(os.path.dirname(led), "parked", os.path.basename(led), point.name)


def _drop_parked(point):
    parked = parked_dir(point)
    if parked and os.path.isdir(parked):
        shutil.rmtree(parked, ignore_errors=True)


def _checkpoint_step(out):
    """The step of a run directory's checkpoint (from the file itself), or None."""
    path = os.path.join(out, "checkpoint.h5")
    if not os.path.isfile(path):
        return None
    from mpigran.io import read_checkpoint_attrs
    try:
        return int(read_checkpoint_attrs(path)["step"])
    except Exception:  # noqa: BLE001 - a damaged or foreign file has no step
        return None


def _read_meta(dirpath):
    try:
        with open(os.path.join(dirpath, PARK_META)) as f:
            meta = json.load(f)
        return meta if isinstance(meta, dict) else None
    except (OSError, ValueError):
        return None


def _same_code(a, b):
    """Whether two commits hold the same mpigran package (its git tree), so that a run
    begun on one continues bit for bit on the other. A commit unknown or with local
    changes (``+dirty``) never matches."""
    if not a or not b or a.endswith("+dirty") or b.endswith("+dirty"):
        return False
    if a == b:
        return True
    try:
        trees = [subprocess.run(["git", "-C", REPO, "rev-parse", f"{c}:mpigran"],
                                capture_output=True, text=True, timeout=10)
                 for c in (a, b)]
    except (OSError, subprocess.SubprocessError):
        return False
    return all(t.returncode == 0 for t in trees) and trees[0].stdout == trees[1].stdout


def _gzip_copy(src, dst):
    with open(src, "rb") as a, open(dst, "wb") as raw:
        # mtime 0: the same file gives the same bytes (no spurious change to commit)
        with gzip.GzipFile(fileobj=raw, mode="wb", compresslevel=6, mtime=0) as b:
            shutil.copyfileobj(a, b, 1 << 20)


def _swap_in(tmp, dst):
    """Replace directory dst by tmp; a reader sees the old copy or the new, whole."""
    old = None
    if os.path.isdir(dst):
        old = f"{dst}.old-{uuid.uuid4().hex[:8]}"
        os.rename(dst, old)
    os.rename(tmp, dst)
    if old:
        shutil.rmtree(old, ignore_errors=True)


def park_point(point, root):
    """Keep gzip copies of a stopped point's checkpoint and run.h5, with parked.json,
    in ``parked_dir``; returns that directory, or None: no ledger, no stopped run with a
    checkpoint here, or a copy of the same scene already as far on (a point begun
    afresh never replaces the copy of a longer run)."""
    src, dst = point.out(root), parked_dir(point)
    if dst is None or not all(os.path.isfile(os.path.join(src, f)) for f in PARK_FILES):
        return None
    try:
        with open(os.path.join(src, "status.json")) as f:
            status = json.load(f)
    except (OSError, ValueError):
        return None
    step = _checkpoint_step(src)
    if status.get("state") != "stopped" or step is None:
        return None
    from mpigran import ledger
    text = point.scene_text()
    meta = {"name": point.name, "scene_hash": ledger.scene_hash(text),
            "protocol": ledger.protocol(text),
            "commit": (status.get("provenance") or {}).get("commit"),
            "step": step, "host": socket.gethostname(),
            "parked": datetime.datetime.now(datetime.timezone.utc).isoformat(
                timespec="seconds")}
    have = _read_meta(dst)
    if (have and (have.get("scene_hash"), have.get("protocol"))
            == (meta["scene_hash"], meta["protocol"])
            and isinstance(have.get("step"), int) and have["step"] >= step):
        return None
    os.makedirs(os.path.dirname(dst), exist_ok=True)
    tmp = tempfile.mkdtemp(prefix=f".{point.name}.", dir=os.path.dirname(dst))
    try:
        for f in PARK_FILES:
            _gzip_copy(os.path.join(src, f), os.path.join(tmp, f + ".gz"))
        with open(os.path.join(tmp, PARK_META), "w") as f:
            json.dump(meta, f, indent=1)
            f.write("\n")
        _swap_in(tmp, dst)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return dst


def unpark_point(point, root):
    """Put a point's parked copy into its run directory when that holds no checkpoint
    as far on, and the copy is of the same scene and protocol, made by the same mpigran
    code. Returns a note for the log (what was done, or why the copy was left alone),
    or None: no copy, or the directory's own checkpoint is at least as far on."""
    src = parked_dir(point)
    out = point.out(root)
    if src is None or not os.path.isdir(src):
        return None
    meta = _read_meta(src)
    if meta is None or not isinstance(meta.get("step"), int):
        return "its parked copy, unreadable, left alone"
    here_step = _checkpoint_step(out)
    if here_step is not None and here_step >= meta["step"]:
        return None
    from mpigran import ledger
    text = point.scene_text()
    if (meta.get("scene_hash"), meta.get("protocol")) != (ledger.scene_hash(text),
                                                         ledger.protocol(text)):
        return "its parked copy, of another scene or protocol, left alone"
    # the commit of the mpigran that will run it (``provenance``: also an older tree's,
    # driven by this driver)
    here = ledger.provenance()["commit"]
    if not _same_code(meta.get("commit"), here):
        return (f"its parked copy (commit {meta.get('commit')}) left alone: this is "
                f"{here}, other code; continue it on its own commit")
    os.makedirs(out, exist_ok=True)
    tmps = []
    try:
        # both files whole before either replaces the directory's own
        for f in PARK_FILES:
            tmp = os.path.join(out, f"{f}.parked-{uuid.uuid4().hex[:8]}")
            tmps.append(tmp)
            with gzip.open(os.path.join(src, f + ".gz"), "rb") as a, open(tmp, "wb") as b:
                shutil.copyfileobj(a, b, 1 << 20)
        for f, tmp in zip(PARK_FILES, tmps):
            os.replace(tmp, os.path.join(out, f))
    except (OSError, EOFError, gzip.BadGzipFile) as e:
        return f"its parked copy, unreadable ({e}), left alone"
    finally:
        for tmp in tmps:
            if os.path.exists(tmp):
                os.unlink(tmp)
    return (f"from its parked copy (step {meta['step']}, parked on {meta.get('host')} "
            f"at {meta.get('parked')})")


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
    cmd = LAUNCH.prefix() + [sys.executable, "-m", "mpigran", "run"]
    if os.path.isfile(ckpt) and os.path.isfile(os.path.join(out, "run.h5")):
        return cmd + ["--restart", ckpt], "continued"
    cmd += [os.path.join(HERE, point.scene), "--out", out]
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


# ---------------------------------------------------------------- SIGTERM, run attempts

_stop = threading.Event()
_children = set()            # live mpigran runs (set.add/discard/list() hold the GIL)


def _on_sigterm(signum, frame):
    _stop.set()
    for p in list(_children):
        try:
            p.send_signal(signal.SIGTERM)
        except OSError:
            pass


def _install_sigterm():
    try:
        signal.signal(signal.SIGTERM, _on_sigterm)
    except ValueError:
        pass      # not the main thread


def _slurm_ids(env=None):
    env = os.environ if env is None else env
    return {k: env[k] for k in SLURM_KEYS if env.get(k)}


def _attempt(cmd, out):
    """Run cmd with its stdout and stderr appended to out/driver.log under a header line;
    returns (exit status, the last line the run wrote)."""
    if _stop.is_set():
        raise Stopped("SIGTERM before the run started")
    path = os.path.join(out, LOG)
    slurm = " ".join(f"{k}={v}" for k, v in _slurm_ids().items())
    now = datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds")
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    with open(path, "ab") as log:
        log.write(f"=== {now} {socket.gethostname()} pid {os.getpid()}"
                  f"{' ' + slurm if slurm else ''}: {shlex.join(cmd)}\n".encode())
        log.flush()
        start = log.tell()
        p = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT,
                             stdin=subprocess.DEVNULL, env=env)
        _children.add(p)
        if _stop.is_set():          # SIGTERM between the check above and the start
            p.send_signal(signal.SIGTERM)
        try:
            rc = p.wait()
        finally:
            _children.discard(p)
    with open(path, "rb") as log:
        log.seek(start)
        lines = [ln for ln in log.read().decode(errors="replace").splitlines() if ln.strip()]
    return rc, (lines[-1].strip() if lines else "(no output)")


def _stopped(rc):
    return rc in (EXIT_STOPPED, -signal.SIGTERM)


# ------------------------------------------------------------------------- the lock

def _alive(pid):
    try:
        os.kill(pid, 0)
    except OSError as e:
        return e.errno == errno.EPERM
    return True


def read_lock(path):
    """The lock at path as a dict (``token`` identifies it), None if there is none. An
    old-format lock ("host pid") has its file's mtime as heartbeat."""
    try:
        with open(path, "rb") as f:
            raw = f.read()
        mtime = os.stat(path).st_mtime
    except FileNotFoundError:
        return None
    text = raw.decode(errors="replace")
    try:
        info = json.loads(text)
        if isinstance(info, dict) and "host" in info and "pid" in info:
            info.setdefault("heartbeat", mtime)
            info.setdefault("token", hashlib.sha1(raw).hexdigest())
            return info
    except ValueError:
        pass
    words = text.split()
    token = "old:" + hashlib.sha1(raw).hexdigest()
    if len(words) == 2 and words[1].lstrip("-").isdigit():
        return {"host": words[0], "pid": int(words[1]), "heartbeat": mtime, "token": token,
                "old_format": True}
    return {"host": None, "pid": -1, "heartbeat": mtime, "token": token, "unreadable": True}


def _squeue_state(job_id):
    """"running", "gone" or None (unknown: no squeue, it failed or hung)."""
    if not shutil.which("squeue"):
        return None
    try:
        r = subprocess.run(["squeue", "-h", "-j", str(job_id), "-o", "%T"],
                           capture_output=True, text=True, timeout=SQUEUE_TIMEOUT,
                           stdin=subprocess.DEVNULL)
    except (OSError, subprocess.SubprocessError):
        return None
    if r.returncode != 0:
        # a job the controller no longer knows; anything else (controller down) is unknown
        return "gone" if "invalid job id" in r.stderr.lower() else None
    states = r.stdout.split()
    return "running" if any(s in SLURM_ALIVE for s in states) else "gone"


def takeover_reason(info, stale_after=STALE_AFTER, now=None, env=None):
    """Why the lock ``info`` (from read_lock) may be taken over, or None to respect it."""
    now = time.time() if now is None else now
    age = now - float(info.get("heartbeat", now))
    if info.get("unreadable"):
        # a lock being written is complete within milliseconds
        return "unreadable lock" if age > 5 else None
    host, pid = info.get("host"), int(info.get("pid", -1))
    if host == socket.gethostname() and not (pid > 0 and _alive(pid)):
        return f"its holder, pid {pid} of this host, is gone"
    if info.get("old_format") and host == socket.gethostname():
        return None     # a live driver of before the heartbeat: it never refreshes
    if age > stale_after:
        return f"its heartbeat is {age:.0f} s old"
    theirs, mine = info.get("slurm") or {}, _slurm_ids(env)

    def task(ids):
        if ids.get("SLURM_ARRAY_JOB_ID") and ids.get("SLURM_ARRAY_TASK_ID"):
            return ids["SLURM_ARRAY_JOB_ID"], ids["SLURM_ARRAY_TASK_ID"]
        return ids.get("SLURM_JOB_ID")

    if task(theirs) and task(theirs) == task(mine):
        a, b = theirs.get("SLURM_RESTART_COUNT", "0"), mine.get("SLURM_RESTART_COUNT", "0")
        if a != b:
            return f"Slurm requeued the task (restart {a} -> {b})"
        return None                      # this very job (another step of it): respect
    job = theirs.get("SLURM_JOB_ID")
    if job and _squeue_state(job) == "gone":
        return f"Slurm job {job} is not running"
    return None


def _record(token, start):
    now = time.time()
    rec = {"host": socket.gethostname(), "pid": os.getpid(), "start": start,
           "heartbeat": now, "token": token}
    slurm = _slurm_ids()
    if slurm:
        rec["slurm"] = slurm
    return rec


def _write_tmp(path, rec):
    tmp = f"{path}.{rec['token']}.{time.monotonic_ns()}.tmp"
    with open(tmp, "w") as f:
        json.dump(rec, f)
    return tmp


def _create(path, rec):
    """Create the lock at path with rec, complete, only if there is none: True if made."""
    tmp = _write_tmp(path, rec)
    try:
        os.link(tmp, path)                   # atomic, never replaces
        return True
    except FileExistsError:
        return False
    except OSError:                          # a file system without hard links
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            return False
        with os.fdopen(fd, "w") as f:
            json.dump(rec, f)
        return True
    finally:
        os.unlink(tmp)


def _mutex(path, token):
    return f"{path}.takeover-{hashlib.sha1(token.encode()).hexdigest()[:16]}"


def _hold(mutex):
    """Create the O_EXCL file ``mutex``: True if this call made it."""
    try:
        os.close(os.open(mutex, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644))
        return True
    except FileExistsError:
        try:       # left by a process that died within the few lines it guards: clear it
            if time.time() - os.stat(mutex).st_mtime > 60:
                os.unlink(mutex)
        except FileNotFoundError:
            pass
        return False


def _take_over(path, stale, rec, stale_after):
    """Replace the stale lock ``stale`` by rec; False if another claimant (or the holder's
    heartbeat) is at it or the lock changed meanwhile. Whoever changes an existing lock
    holds the O_EXCL file named after that lock's token while doing it."""
    mutex = _mutex(path, stale["token"])
    if not _hold(mutex):
        return False
    try:
        cur = read_lock(path)
        if cur is None:
            return _create(path, rec)
        if cur["token"] != stale["token"] or takeover_reason(cur, stale_after) is None:
            return False
        os.replace(_write_tmp(path, rec), path)
        return True
    finally:
        os.unlink(mutex)


def claim(out, stale_after=STALE_AFTER):
    """Take out/driver.lock: (token, None) if it was free, (token, why) if a stale lock
    was taken over, (None, None) if a live driver holds it."""
    path = os.path.join(out, LOCK)
    token = uuid.uuid4().hex
    rec = _record(token, time.time())
    for attempt in range(6):
        if attempt:
            time.sleep(0.02 * attempt)     # another claimant is at it: let it finish
        if _create(path, rec):
            return token, None
        info = read_lock(path)
        if info is None:
            continue                         # released meanwhile: try again
        why = takeover_reason(info, stale_after)
        if why is None:
            return None, None
        if _take_over(path, info, rec, stale_after):
            who = f"{info.get('host')} pid {info.get('pid')}"
            return token, f"lock of {who} taken over: {why}"
    return None, None


class Heartbeat:
    """Refreshes the heartbeat of the lock at path (ours: ``token``) every ``every``
    seconds from a daemon thread; stops refreshing if the lock is no longer ours."""

    def __init__(self, path, token, every=None):
        self.path, self.token = path, token
        self.every = HEARTBEAT_EVERY if every is None else every
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True,
                                       name=f"heartbeat {os.path.basename(os.path.dirname(path))}")
        self.thread.start()

    def _run(self):
        mutex = _mutex(self.path, self.token)
        while not self.done.wait(self.every):
            if not _hold(mutex):
                continue                     # being taken over right now
            try:
                cur = read_lock(self.path)
                if cur is None or cur.get("token") != self.token:
                    return
                cur["heartbeat"] = time.time()
                os.replace(_write_tmp(self.path, cur), self.path)
            except OSError:
                pass
            finally:
                os.unlink(mutex)

    def stop(self):
        self.done.set()
        self.thread.join()


def release(out, token=None):
    """Remove out/driver.lock if it is ours (``token``; None: whoever holds it)."""
    path = os.path.join(out, LOCK)
    if token is None:
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        return
    mutex = _mutex(path, token)
    for _ in range(100):
        if _hold(mutex):
            break
        time.sleep(0.01)
    else:
        return                      # a take-over that does not end: it is not ours now
    try:
        cur = read_lock(path)
        if cur is not None and cur.get("token") == token:
            os.unlink(path)
    finally:
        os.unlink(mutex)


# --------------------------------------------------------------------------- points

def _run_one(point, root, in_process, stale_after=STALE_AFTER):
    out = point.out(root)
    os.makedirs(out, exist_ok=True)
    if _stop.is_set():
        raise Stopped("SIGTERM before the run started")
    token, why = claim(out, stale_after)
    if token is None:
        return point, HELD, 0.0
    beat = Heartbeat(os.path.join(out, LOCK), token)
    try:
        p, how, dt = _run_claimed(point, root, in_process)
        return p, how + (f" ({why})" if why else ""), dt
    finally:
        beat.stop()
        release(out, token)


def _run_claimed(point, root, in_process):
    t0 = time.monotonic()
    out = point.out(root)
    # the to-do list is made once: another driver on the same directory may have
    # finished this point since
    if point_done(point, root):
        return point, "finished meanwhile, skipped", 0.0
    if in_process:
        run_in_process(point, root)
        record_point(point, root)
        return point, "in-process", time.monotonic() - t0
    note = unpark_point(point, root)
    cmd, how = _command(point, root)
    if note:
        how += f" {note}" if note.startswith("from") else f" ({note})"
    rc, tail = _attempt(cmd, out)
    if rc == 0 and how.startswith("continued") and not finished(out, point.done):
        rc = -1
    if rc != 0 and how.startswith("continued") and not _stopped(rc) and not _stop.is_set():
        # a checkpoint of another scene or a damaged one: start the point afresh
        for f in ("checkpoint.h5", "run.h5"):
            try:
                os.unlink(os.path.join(out, f))
            except OSError:
                pass
        cmd, how = _command(point, root)
        how = "started afresh (the checkpoint could not be continued)"
        rc, tail = _attempt(cmd, out)
    if _stopped(rc) or (rc != 0 and _stop.is_set()):
        # stopped by SIGTERM after its checkpoint: keep it for the next attempt
        parked = None
        if LAUNCH.park:
            try:
                parked = park_point(point, root)
            except OSError as e:
                tail += f"; parking failed: {e}"
        raise Stopped(f"mpigran run stopped by SIGTERM ({tail})"
                      + (f"; parked in {parked}" if parked else ""))
    if rc != 0:
        raise RuntimeError(f"{point.name}: mpigran run exited {rc}: {tail}")
    record_point(point, root)
    return point, how, time.monotonic() - t0


def run_points(points, root, workers=2, in_process=False, log=print,
               stale_after=STALE_AFTER, stopped=None):
    """Run every unfinished point; returns (ran, skipped, failed) name lists. Points
    stopped by SIGTERM go to ``stopped`` (a list) if given."""
    os.makedirs(root, exist_ok=True)
    todo = [p for p in points if not point_done(p, root)]
    skipped = [p.name for p in points if p not in todo]
    if skipped:
        log(f"{len(skipped)} of {len(points)} points already finished, skipped")
    ran, failed = [], []
    stopped = [] if stopped is None else stopped

    def outcome(k, p, fut_result):
        try:
            _, how, dt = fut_result()
            ran.append(p.name)
            log(f"[{k}/{len(todo)}] {p.name}: {how}, {dt:.0f} s")
        except Stopped as e:
            stopped.append(p.name)
            log(f"[{k}/{len(todo)}] {p.name}: stopped, {e}")
        except Exception as e:  # one bad point must not lose the rest of a sweep
            failed.append(p.name)
            log(f"[{k}/{len(todo)}] {p.name}: FAILED {e}")

    if in_process or workers <= 1:
        for k, p in enumerate(todo, 1):
            outcome(k, p, lambda p=p: _run_one(p, root, in_process, stale_after))
        return ran, skipped, failed
    with ThreadPoolExecutor(max_workers=workers) as pool:
        futs = {pool.submit(_run_one, p, root, False, stale_after): p for p in todo}
        for k, fut in enumerate(as_completed(futs), 1):
            outcome(k, futs[fut], fut.result)
    return ran, skipped, failed


def run_point(points, k, root, in_process=False, stale_after=STALE_AFTER, log=print):
    """Run point k alone (``--point``): exit status 0 when it is finished, 143 when its
    run was stopped by SIGTERM, 75 when another driver holds it, 1 on failure, 2 when k
    is out of range."""
    if not 0 <= k < len(points):
        rng = f"0..{len(points) - 1}" if points else "none: the sweep has no points"
        print(f"--point {k}: out of range ({rng})", file=sys.stderr)
        return 2
    p = points[k]
    if point_done(p, root):
        log(f"[{k}] {p.name}: already finished, skipped")
        return 0
    try:
        _, how, dt = _run_one(p, root, in_process, stale_after)
    except Stopped as e:
        log(f"[{k}] {p.name}: stopped, {e}")
        return EXIT_STOPPED
    except Exception as e:
        log(f"[{k}] {p.name}: FAILED {e}")
        return 1
    log(f"[{k}] {p.name}: {how}" + ("" if how == HELD else f", {dt:.0f} s"))
    if how == HELD:
        return EXIT_HELD
    return 0 if point_done(p, root) else 1


def make_report(points, root, report_dir=None):
    """The report of the sweep's finished points (what a sweep ends with); returns
    report()'s dict, or None if no point is finished."""
    done = [p.out(root) if finished(p.out(root), p.done) else p.ledger_file(LAUNCH.ledger)
            for p in points if point_done(p, root)]
    print(f"report: {len(done)} of {len(points)} points finished")
    if not done:
        print("report: no finished runs")
        return None
    from mpigran.analysis import report
    res = report(done, report_dir or os.path.join(root, "report"))
    print(f"report: {len(res['figures'])} figures, {res['summary']}")
    return res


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
    mode = ap.add_mutually_exclusive_group()
    mode.add_argument("--list", action="store_true",
                      help="print the points, each after its 0-based index K, and exit")
    mode.add_argument("--count", action="store_true", help="print the number of points and exit")
    mode.add_argument("--point", type=int, metavar="K",
                      help="run only point K of --list (e.g. $SLURM_ARRAY_TASK_ID), no report; "
                           "exit 0 finished, 143 stopped by SIGTERM, 75 held by another driver")
    mode.add_argument("--report-only", action="store_true",
                      help="only make the report of the finished points")
    mode.add_argument("--park-stopped", action="store_true",
                      help="park every unfinished point whose run directory holds a "
                           "checkpoint (see --park) and exit")
    ap.add_argument("--stale-after", type=float, default=STALE_AFTER, metavar="SECONDS",
                    help="take over a point's lock whose heartbeat is older than this "
                         f"(default {STALE_AFTER:.0f})")
    ap.add_argument("--study", metavar="NAME",
                    help="keep the results ledger docs/data/NAME/<point>.json (SPEC §8): a "
                         "finished point writes its file there, and a point whose file "
                         "holds its scene under today's protocol is done, on any machine")
    ap.add_argument("--ledger", metavar="DIR", help="the ledger directory itself "
                                                  "(instead of docs/data/<study>)")
    ap.add_argument("--park", action="store_true",
                    help="with a ledger: a point stopped by SIGTERM leaves a gzip copy of "
                         "its checkpoint and run.h5 in docs/data/parked/<study>/<point>/ "
                         "(commit it), from which a driver on another machine continues it")
    ap.add_argument("--ranks", type=int, default=1,
                    help="MPI ranks per point (default 1), launched by --launcher")
    ap.add_argument("--launcher", default=None,
                    help="MPI launcher of a point on several ranks (default: the mpiexec "
                         "of this Python's environment; e.g. 'srun' on a cluster)")
    ap.add_argument("--set", dest="extra", action="append", default=[], metavar="KEY=VALUE",
                    help="a scene override added to every point (repeatable), e.g. "
                         "--set grains.radius_min=0.25")
    return ap


def configure(args):
    """The launch and ledger settings of a driver's arguments (``LAUNCH``); a one-line
    error (exit 2) when --workers x --ranks exceeds the cores."""
    cores = os.cpu_count() or 1
    if args.ranks < 1:
        raise SystemExit("--ranks must be at least 1")
    if args.point is None and not args.in_process and args.workers * args.ranks > cores \
            and not (args.list or args.count or args.report_only or args.park_stopped):
        print(f"--workers {args.workers} x --ranks {args.ranks} = "
              f"{args.workers * args.ranks} processes exceed the {cores} cores here",
              file=sys.stderr)
        raise SystemExit(2)
    if args.in_process and args.ranks > 1:
        print("--in-process runs points on one rank: drop --ranks", file=sys.stderr)
        raise SystemExit(2)
    LAUNCH.ranks = args.ranks
    LAUNCH.launcher = args.launcher
    LAUNCH.ledger = args.ledger or (os.path.join(LEDGERS, args.study) if args.study
                                    else None)
    LAUNCH.park = args.park
    if (args.park or args.park_stopped) and not LAUNCH.ledger:
        print("--park needs a ledger (--study or --ledger)", file=sys.stderr)
        raise SystemExit(2)


def main_common(args, points):
    configure(args)
    if args.extra:
        points = [replace(p, overrides=[*p.overrides, *args.extra]) for p in points]
    if args.count:
        print(len(points))
        return 0
    if args.list:
        try:
            for k, p in enumerate(points):
                print(k, p.name, p.scene, " ".join(p.overrides))
            sys.stdout.flush()
        except BrokenPipeError:       # --list | head
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    if args.report_only:
        return 0 if make_report(points, args.out, args.report) else 1
    if args.park_stopped:
        for p in points:
            out = p.out(args.out)
            if point_done(p, args.out) or not os.path.isdir(out):
                continue
            token, _ = claim(out, args.stale_after)
            if token is None:
                print(f"{p.name}: {HELD}")
                continue
            try:
                where = park_point(p, args.out)
            finally:
                release(out, token)
            if where:
                print(f"{p.name}: parked in {where}")
        return 0
    if not args.in_process:
        _install_sigterm()
    if args.point is not None:
        return run_point(points, args.point, args.out, in_process=args.in_process,
                         stale_after=args.stale_after)
    t0 = time.monotonic()
    stopped = []
    ran, skipped, failed = run_points(points, args.out, workers=args.workers,
                                      in_process=args.in_process,
                                      stale_after=args.stale_after, stopped=stopped)
    print(f"sweep: {len(ran)} ran, {len(skipped)} skipped, {len(failed)} failed"
          + (f", {len(stopped)} stopped by SIGTERM" if stopped else "")
          + f" in {time.monotonic() - t0:.0f} s")
    if stopped or _stop.is_set():
        return EXIT_STOPPED
    if not args.no_report:
        make_report(points, args.out, args.report)
    return 1 if failed else 0


def nu_label(nu):
    """A solid fraction in a point's name: three decimals as always, four where the steps
    of 0.0025 need them (0.8125 and 0.812 must not share a name)."""
    return f"{nu:.3f}" if abs(round(nu, 3) - nu) < 1e-12 else f"{nu:.4f}"


def fmt(x):
    """A short, filename-safe rendering of a number (0.805 -> 0.805, 1e-05 -> 1e-05)."""
    return f"{x:g}"
