"""The sweep drivers on a cluster: points run one by one (``--point K``, a Slurm array
task) give the pool's report; driver.log; the point lock (heartbeat, stale holders,
requeued Slurm tasks, squeue, race-free take-over); the Slurm scripts with fake
sbatch / scontrol. Tiny boxes (6x6 static points, about a second each)."""
import importlib.util
import json
import multiprocessing
import os
import shutil
import signal
import socket
import subprocess
import sys
import time

import numpy as np
import pytest

from scenes import assert_same_run

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
DRIVER = os.path.join(ROOT, "jobs", "paper", "sweep_static.py")
SLURM = os.path.join(ROOT, "jobs", "slurm")
# one 6x6 frictionless seed per solid fraction: a point runs in about a second
TINY = ["--n-side", "6", "--mu", "0", "--seeds", "1"]
SLURM_VARS = ("SLURM_JOB_ID", "SLURM_ARRAY_JOB_ID", "SLURM_ARRAY_TASK_ID",
              "SLURM_RESTART_COUNT")


def _sweep():
    spec = importlib.util.spec_from_file_location("sweep_static", DRIVER)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod, sys.modules["sweeplib"]


SWEEP, LIB = _sweep()


def _env(**slurm):
    env = {k: v for k, v in os.environ.items() if k not in SLURM_VARS}
    env.update({k: str(v) for k, v in slurm.items()})
    return env


def _driver(*args, env=None, timeout=300):
    return subprocess.run([sys.executable, DRIVER, *args], capture_output=True, text=True,
                          env=env or _env(), timeout=timeout, cwd=ROOT)


def _tiny_point(nu):
    return SWEEP.points({"nu": (nu,), "mu": (0.0,), "n_side": (6,), "seeds": (1,)})[0]


def _write_lock(out, host="node-elsewhere", pid=4242, age=0.0, slurm=None):
    now = time.time()
    rec = {"host": host, "pid": pid, "start": now - age - 60, "heartbeat": now - age,
           "token": f"test-{host}-{pid}-{age}"}
    if slurm:
        rec["slurm"] = {k: str(v) for k, v in slurm.items()}
    os.makedirs(out, exist_ok=True)
    path = os.path.join(out, "driver.lock")
    with open(path, "w") as f:
        json.dump(rec, f)
    return path


def _summary(root):
    """summary.md of a sweep's report with the sweep directory's own path taken out."""
    with open(os.path.join(root, "report", "summary.md")) as f:
        return f.read().replace(str(root), "ROOT")


def _term_in_stage_1(proc, log, settle=0.5):
    """Wait until the run's log.txt shows stage 1 under way, then SIGTERM the driver;
    returns its output."""
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        if os.path.isfile(log) and "stage 1" in open(log).read():
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read()
    time.sleep(settle)
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=60)
    return text


def _log_runs(path):
    """driver.log: the attempts, each (header line, [the lines the run wrote])."""
    runs = []
    with open(path) as f:
        for line in f.read().splitlines():
            if line.startswith("=== "):
                runs.append((line, []))
            else:
                assert runs, f"output before any header in {path}: {line!r}"
                runs[-1][1].append(line)
    return runs


# ---------------------------------------------------------------- --point, --report-only

def test_points_one_by_one_give_the_pool_report(tmp_path):
    """A sweep run as --point 0..N-1 (one driver process each, as a Slurm array runs it)
    then --report-only makes the same summary as the pool on another directory; the
    points land in the directories --list names; each point's driver.log holds its run's
    output under a header with the date, host and command."""
    args = TINY + ["--nu", "0.80", "0.84", "0.88"]
    pool, one = tmp_path / "pool", tmp_path / "one"
    r = _driver(*args, "--out", str(pool), "--workers", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    n = int(_driver(*args, "--count").stdout)
    listed = _driver(*args, "--list").stdout.splitlines()
    assert n == 3 == len(listed)
    for k in range(n):
        r = _driver(*args, "--out", str(one), "--point", str(k), "--workers", "1")
        assert r.returncode == 0, r.stdout + r.stderr
        assert "report" not in r.stdout
        index, name = listed[k].split()[:2]
        assert index == str(k) and f"[{k}] {name}: started" in r.stdout
        assert LIB.finished(str(one / name), "step_strain")
        assert sorted(os.listdir(one)) == sorted(ln.split()[1] for ln in listed[:k + 1])
    assert not (one / "report").exists()
    r = _driver(*args, "--out", str(one), "--report-only")
    assert r.returncode == 0 and f"{n} of {n} points finished" in r.stdout, r.stdout
    text = _summary(one)
    assert text == _summary(pool)
    assert f"{n} run(s) from" in text and "## Fig. 2" in text
    for nu in ("0.800", "0.840", "0.880"):
        assert f"| 0.00 | 6x6 | {nu} | 1 |" in text

    # driver.log: one attempt, headed by date, host and the mpigran command; the run's
    # stage results (stdout) in it, one line per result group of run.h5
    from mpigran.io import open_run
    name = listed[0].split()[1]
    (header, lines), = _log_runs(one / name / "driver.log")
    assert socket.gethostname() in header and "-m mpigran run" in header
    assert f"--out {one / name}" in header and "--quiet" not in header
    assert time.strftime("%Y-%m-%d", time.gmtime()) in header
    for group in open_run(str(one / name)).results:
        i, _, kind = group.partition("_")
        assert any(f"stage {i} {kind} done" in ln for ln in lines), (group, lines)
    assert not (one / name / "driver.err").exists()
    # a finished point: exit 0 at once, nothing appended
    r = _driver(*args, "--out", str(one), "--point", "0")
    assert r.returncode == 0 and "already finished" in r.stdout
    assert len(_log_runs(one / name / "driver.log")) == 1


def test_report_only_without_finished_points(tmp_path):
    r = _driver(*TINY, "--nu", "0.8", "--out", str(tmp_path / "none"), "--report-only")
    assert r.returncode == 1 and "no finished runs" in r.stdout


@pytest.mark.parametrize("k", ["3", "-1"])
def test_point_out_of_range(tmp_path, k):
    """--point outside 0..N-1: one line on stderr naming the range, exit 2, nothing
    made."""
    r = _driver(*TINY, "--nu", "0.80", "0.84", "0.88", "--out", str(tmp_path / "s"),
                "--point", k)
    assert r.returncode == 2
    assert r.stderr.strip().splitlines() == [f"--point {k}: out of range (0..2)"]
    assert not (tmp_path / "s").exists()


def test_failed_run_quotes_the_last_line_of_driver_log(tmp_path):
    """A run that fails: the driver exits nonzero and quotes the last line the run
    wrote in driver.log."""
    root = tmp_path / "s"
    r = _driver(*TINY, "--nu", "0.8", "--out", str(root), "--point", "0",
                "--set", "contact.mu=-1")
    assert r.returncode == 1, r.stdout + r.stderr
    (name,) = os.listdir(root)
    (_, lines), = _log_runs(root / name / "driver.log")
    assert lines and "FAILED" in r.stdout and r.stdout.rstrip().endswith(lines[-1].strip())
    assert not os.path.exists(root / name / "driver.lock")


def test_unusable_checkpoint_starts_the_point_afresh(tmp_path):
    """A point whose checkpoint cannot be continued (a damaged file): the continuation
    fails, the point is started afresh in the same call and finishes; driver.log holds
    both attempts."""
    root = tmp_path / "s"
    p = _tiny_point(0.8)
    out = p.out(str(root))
    os.makedirs(out)
    for f in ("checkpoint.h5", "run.h5"):
        with open(os.path.join(out, f), "wb") as fh:
            fh.write(b"not an HDF5 file")
    r = _driver(*TINY, "--nu", "0.8", "--out", str(root), "--point", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "started afresh" in r.stdout and LIB.finished(out, p.done)
    (h1, l1), (h2, _) = _log_runs(os.path.join(out, "driver.log"))
    assert "--restart" in h1 and l1 and "--restart" not in h2


def test_sigterm_stops_a_pool_at_its_checkpoints(tmp_path):
    """SIGTERM to a pool driver reaches its runs: each writes its checkpoint and stops,
    the driver exits 143 without a report and releases the locks; the same command then
    continues the points (the runs' checkpoints are where --point would resume)."""
    root = tmp_path / "s"
    args = TINY + ["--nu", "0.8", "0.84", "--out", str(root), "--workers", "2",
                   "--set", "stages.1.ke_threshold=1e-40",
                   "--set", "stages.1.max_steps=50000000"]
    proc = subprocess.Popen([sys.executable, DRIVER, *args], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    outs = [_tiny_point(nu).out(str(root)) for nu in (0.8, 0.84)]
    deadline = time.time() + 60
    while time.time() < deadline and proc.poll() is None:
        logs = [os.path.join(o, "log.txt") for o in outs]
        if all(os.path.isfile(f) and "stage 1" in open(f).read() for f in logs):
            break
        time.sleep(0.2)
    assert proc.poll() is None, proc.stdout.read()
    time.sleep(0.5)
    proc.send_signal(signal.SIGTERM)
    text, _ = proc.communicate(timeout=60)
    assert proc.returncode == 143, text
    assert text.count("stopped") >= 2 and "2 stopped by SIGTERM" in text
    assert "report:" not in text
    for o in outs:
        assert os.path.isfile(os.path.join(o, "checkpoint.h5"))
        assert not os.path.exists(os.path.join(o, "driver.lock"))
        (_, lines), = _log_runs(os.path.join(o, "driver.log"))
        assert any("stopped by SIGTERM" in ln for ln in lines)


# --------------------------------------------------------------------------- the lock

def test_dead_holder_elsewhere_is_taken_over_and_the_point_continued(tmp_path):
    """A point interrupted mid-run (a checkpoint, run.h5 without the last result) whose
    driver.lock names a process of another host with a heartbeat an hour old: --point
    takes the lock over, continues from the checkpoint, finishes, and the run equals an
    uninterrupted one bitwise; the lock is gone afterwards."""
    from mpigran.domain import self_world
    from mpigran.io import open_run
    from mpigran.scene import load_scene
    from mpigran.simulation import Simulation
    p = _tiny_point(0.88)
    ref, root = tmp_path / "ref", tmp_path / "sweep"
    LIB.run_in_process(p, str(ref))
    steps = int(open_run(p.out(str(ref))).series["step"][-1])

    out = p.out(str(root))
    scene = load_scene(os.path.join(LIB.HERE, p.scene), p.all_overrides())
    sim = Simulation(scene, out, world=self_world(), progress=False)
    try:
        assert sim.run(until_step=steps // 2) is False
    finally:
        sim.close()
    assert os.path.isfile(os.path.join(out, "checkpoint.h5"))
    assert not LIB.finished(out, p.done)
    lock = _write_lock(out, age=3600)

    r = _driver(*TINY, "--nu", "0.88", "--out", str(root), "--point", "0")
    assert r.returncode == 0, r.stdout + r.stderr
    assert f"[0] {p.name}: continued" in r.stdout
    assert "node-elsewhere pid 4242 taken over" in r.stdout and "heartbeat" in r.stdout
    assert LIB.finished(out, p.done) and not os.path.exists(lock)
    (header, _), = _log_runs(os.path.join(out, "driver.log"))
    assert "--restart" in header
    assert_same_run(out, p.out(str(ref)), "continued vs uninterrupted")
    a, b = open_run(out).results, open_run(p.out(str(ref))).results
    assert a.keys() == b.keys()
    for g in a:
        for key, v in a[g].items():
            assert np.array_equal(v, b[g][key]), (g, key)


def test_live_holder_elsewhere_is_respected(tmp_path):
    """A lock of another host with a fresh heartbeat: --point leaves the point alone
    (exit 75, the lock untouched, nothing run); with --stale-after below the heartbeat's
    age the same lock is taken over and the point runs."""
    root = tmp_path / "s"
    p = _tiny_point(0.8)
    out = p.out(str(root))
    lock = _write_lock(out, age=5)
    before = open(lock).read()
    r = _driver(*TINY, "--nu", "0.8", "--out", str(root), "--point", "0")
    assert r.returncode == 75, r.stdout + r.stderr
    assert "running in another driver" in r.stdout
    assert open(lock).read() == before and not os.path.exists(os.path.join(out, "run.h5"))
    assert not os.path.exists(os.path.join(out, "driver.log"))
    r = _driver(*TINY, "--nu", "0.8", "--out", str(root), "--point", "0",
                "--stale-after", "2")
    assert r.returncode == 0, r.stdout + r.stderr
    assert "taken over" in r.stdout and LIB.finished(out, p.done)


def test_requeued_slurm_task_takes_over(tmp_path):
    """A lock of the same array task at restart count 0, on another host with a fresh
    heartbeat (the node was lost): the task requeued (restart count 1) takes it over and
    runs the point; the lock it held named its Slurm ids."""
    root = tmp_path / "s"
    p = _tiny_point(0.8)
    out = p.out(str(root))
    ids = {"SLURM_JOB_ID": 778, "SLURM_ARRAY_JOB_ID": 777, "SLURM_ARRAY_TASK_ID": 0}
    _write_lock(out, age=1, slurm={**ids, "SLURM_RESTART_COUNT": 0})
    r = _driver(*TINY, "--nu", "0.8", "--out", str(root), "--point", "0",
                env=_env(**ids, SLURM_RESTART_COUNT=1))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "requeued" in r.stdout and "restart 0 -> 1" in r.stdout
    assert LIB.finished(out, p.done) and not os.path.exists(os.path.join(out, "driver.lock"))
    (header, _), = _log_runs(os.path.join(out, "driver.log"))
    assert "SLURM_ARRAY_JOB_ID=777" in header and "SLURM_RESTART_COUNT=1" in header


def test_takeover_rules(tmp_path, monkeypatch):
    """Which locks claim() takes over: the Slurm rules need the same task at another
    restart count; another task's or the same attempt's lock is respected; old "host pid"
    locks are read (their mtime is their heartbeat)."""
    for k in SLURM_VARS:
        monkeypatch.delenv(k, raising=False)
    monkeypatch.setenv("PATH", str(tmp_path / "nobin"))     # no squeue here
    mine = {"SLURM_JOB_ID": "20", "SLURM_ARRAY_JOB_ID": "10", "SLURM_ARRAY_TASK_ID": "3",
            "SLURM_RESTART_COUNT": "2"}
    for k, v in mine.items():
        monkeypatch.setenv(k, v)
    out = str(tmp_path / "p")

    def claim(**kw):
        _write_lock(out, **kw)
        token, why = LIB.claim(out, stale_after=300)
        return why if token else None

    assert "Slurm requeued" in claim(age=10, slurm={**mine, "SLURM_RESTART_COUNT": "1"})
    assert claim(age=10, slurm={**mine, "SLURM_ARRAY_TASK_ID": "4",
                                "SLURM_JOB_ID": "21"}) is None
    assert claim(age=10, slurm=mine) is None                  # this very attempt
    assert claim(age=10, slurm={"SLURM_JOB_ID": "99"}) is None   # no squeue: unknown
    assert "heartbeat" in claim(age=400, slurm=mine)
    assert "gone" in claim(host=socket.gethostname(), pid=999999999, age=10)
    assert claim(host=socket.gethostname(), pid=os.getppid(), age=10) is None
    # old format: another host's lock respected while fresh, taken over when stale
    path = os.path.join(out, "driver.lock")
    with open(path, "w") as f:
        f.write("node-elsewhere 4242")
    assert LIB.claim(out, stale_after=300) == (None, None)
    os.utime(path, (time.time() - 1000, time.time() - 1000))
    token, why = LIB.claim(out, stale_after=300)
    assert token and "heartbeat" in why
    info = json.load(open(path))
    assert info["token"] == token and info["pid"] == os.getpid()
    assert info["host"] == socket.gethostname() and info["slurm"] == mine
    assert info["heartbeat"] >= info["start"]
    LIB.release(out, token)
    assert not os.path.exists(path)


def test_squeue_decides_for_other_jobs(tmp_path, monkeypatch):
    """A fresh lock of another Slurm job: taken over when squeue reports the job ended
    (empty answer, or a job id it no longer knows), respected while it runs or when
    squeue fails or hangs (no longer than the timeout)."""
    for k in SLURM_VARS:
        monkeypatch.delenv(k, raising=False)
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    calls = tmp_path / "calls"
    (bin_ / "squeue").write_text(f"""#!/bin/sh
echo "$@" >> {calls}
case "$3" in
  501) echo RUNNING ;;
  502) ;;
  503) echo "slurm_load_jobs error: Invalid job id specified" >&2; exit 1 ;;
  504) echo "slurm_load_jobs error: Unable to contact slurm controller" >&2; exit 1 ;;
  505) sleep 20 ;;
esac
""")
    (bin_ / "squeue").chmod(0o755)
    monkeypatch.setenv("PATH", f"{bin_}:{os.environ['PATH']}")
    monkeypatch.setattr(LIB, "SQUEUE_TIMEOUT", 0.5)
    out = str(tmp_path / "p")
    got = {}
    for job in (501, 502, 503, 504, 505):
        _write_lock(out, age=5, slurm={"SLURM_JOB_ID": job})
        t0 = time.monotonic()
        token, why = LIB.claim(out)
        got[job] = (token is not None, why, time.monotonic() - t0)
        if token:
            LIB.release(out, token)
    assert [got[j][0] for j in (501, 502, 503, 504, 505)] == [False, True, True, False, False]
    assert "502 is not running" in got[502][1]
    assert got[505][2] < 5
    assert "-h -j 501" in calls.read_text()


def _claimant(out, barrier, results):
    barrier.wait()
    token, _ = LIB.claim(out, stale_after=300)
    results.put((os.getpid(), token))
    barrier.wait()          # stay alive until all have tried: a live winner holds it


def test_takeover_is_race_free(tmp_path):
    """Four processes claim the same stale lock at once, ten times over: each time
    exactly one wins, and the lock is the winner's."""
    ctx = multiprocessing.get_context("fork")
    out = str(tmp_path / "p")
    for rnd in range(10):
        path = _write_lock(out, age=1000 + rnd)
        barrier, results = ctx.Barrier(4), ctx.Queue()
        procs = [ctx.Process(target=_claimant, args=(out, barrier, results))
                 for _ in range(4)]
        for pr in procs:
            pr.start()
        got = [results.get(timeout=30) for _ in procs]
        for pr in procs:
            pr.join(30)
        winners = [(pid, t) for pid, t in got if t]
        assert len(winners) == 1, (rnd, got)
        info = json.load(open(path))
        assert (info["pid"], info["token"]) == winners[0]
        assert not [f for f in os.listdir(out) if f != "driver.lock"]


def test_heartbeat_refreshes_only_its_own_lock(tmp_path, monkeypatch):
    """The holder's heartbeat moves forward; a lock taken over from it (through the
    take-over path, while the heartbeat beats every millisecond) is never written back by
    the old holder's heartbeat, and the old holder's release leaves it alone."""
    out = str(tmp_path / "p")
    os.makedirs(out)
    path = os.path.join(out, "driver.lock")
    token, why = LIB.claim(out)
    assert token and why is None
    first = json.load(open(path))["heartbeat"]
    beat = LIB.Heartbeat(path, token, every=0.05)
    try:
        deadline = time.time() + 10
        while json.load(open(path))["heartbeat"] == first and time.time() < deadline:
            time.sleep(0.01)
        assert json.load(open(path))["heartbeat"] > first
    finally:
        beat.stop()
    LIB.release(out, token)
    assert not os.path.exists(path)

    # take-overs racing a fast heartbeat (the rule that allows them forced on)
    monkeypatch.setattr(LIB, "takeover_reason", lambda *a, **k: "forced")
    for rnd in range(100):     # an unguarded heartbeat writes back a few in a hundred
        token, _ = LIB.claim(out)
        beat = LIB.Heartbeat(path, token, every=0.001)
        try:
            time.sleep(0.002 * (rnd % 5))
            mine = LIB.read_lock(path)
            other = dict(mine, token=f"other-{rnd}", host="node-elsewhere")
            while not LIB._take_over(path, mine, other, 300):
                time.sleep(0.0005)         # the heartbeat holds the lock's mutex
            time.sleep(0.005)
            assert LIB.read_lock(path)["token"] == f"other-{rnd}", rnd
        finally:
            beat.stop()
        LIB.release(out, token)
        assert LIB.read_lock(path)["token"] == f"other-{rnd}"
        os.unlink(path)
    assert os.listdir(out) == []


# ------------------------------------------------------------------- the Slurm scripts

def test_slurm_scripts_parse():
    for name in ("sweep_array.sbatch", "submit_sweep.sh"):
        r = subprocess.run(["bash", "-n", os.path.join(SLURM, name)], capture_output=True,
                           text=True)
        assert r.returncode == 0, (name, r.stderr)
    text = open(os.path.join(SLURM, "sweep_array.sbatch")).read()
    assert "#SBATCH --requeue" in text and "#SBATCH --signal=B:TERM@" in text


def test_array_script_warms_the_numba_cache(tmp_path):
    """sweep_array.sbatch --warm (the job before the array): the venv named by
    MPIGRAN_ENV, then mpigran.warm, exit 0."""
    r = subprocess.run(["bash", "-x", os.path.join(SLURM, "sweep_array.sbatch"), "--warm"],
                       capture_output=True, text=True, cwd=ROOT, timeout=300,
                       env=_env(MPIGRAN_ENV=os.path.dirname(os.path.dirname(sys.executable))))
    assert r.returncode == 0, r.stderr
    assert "import mpigran.warm as w; w.warm()" in r.stderr     # the -x trace


def _fake_sbatch(bin_, calls):
    bin_.mkdir(exist_ok=True)
    (bin_ / "sbatch").write_text(f"""#!/bin/bash
n=$(( $(cat {calls}.n 2>/dev/null || echo 100) + 1 ))
echo $n > {calls}.n
{{ echo "=== $n"; for a in "$@"; do echo "$a"; done; }} >> {calls}
echo "$n;cluster1"
""")
    (bin_ / "sbatch").chmod(0o755)


def _sbatch_calls(calls):
    out = []
    for block in calls.read_text().split("=== ")[1:]:
        lines = block.splitlines()
        out.append((lines[0], lines[1:]))
    return out


@pytest.mark.parametrize("warm", ["1", "0"])
def test_submit_sweep_array_and_report_dependency(tmp_path, warm):
    """submit_sweep.sh with a fake sbatch: the numba warm-up job, the array over
    0..N-1 (N from --count) at most MAXPAR at once after it, each task given the driver
    and its arguments, then the report job after the whole array (afterany)."""
    bin_, calls = tmp_path / "bin", tmp_path / "calls"
    _fake_sbatch(bin_, calls)
    args = ["--reduced", "--out", str(tmp_path / "sw")]
    env = _env(PATH=f"{bin_}:{os.path.dirname(sys.executable)}:{os.environ['PATH']}",
               MAXPAR="3", LOGDIR=str(tmp_path / "logs"), WARM=warm)
    r = subprocess.run(["bash", os.path.join(SLURM, "submit_sweep.sh"), "sweep_static",
                        *args], capture_output=True, text=True, env=env, cwd=ROOT,
                       timeout=60)
    assert r.returncode == 0, r.stdout + r.stderr
    n = int(_driver(*args, "--count").stdout)
    jobs = _sbatch_calls(calls)
    if warm == "1":
        (wid, wargs), *jobs = jobs
        assert wargs[-2].endswith("sweep_array.sbatch") and wargs[-1] == "--warm"
        assert not any(a.startswith("--dependency") for a in wargs)
    (aid, aargs), (rid, rargs) = jobs
    assert "--parsable" in aargs and f"--array=0-{n - 1}%3" in aargs
    script = [a for a in aargs if a.endswith("sweep_array.sbatch")]
    assert len(script) == 1
    assert aargs[aargs.index(script[0]) + 1:] == ["sweep_static", *args]
    deps = [a for a in aargs if a.startswith("--dependency")]
    assert deps == ([f"--dependency=afterok:{wid}"] if warm == "1" else [])
    assert f"--dependency=afterany:{aid}" in rargs
    assert not any(a.startswith("--array") for a in rargs)
    assert rargs[-len(args) - 2:] == ["sweep_static", *args, "--report-only"]
    assert f"array job {aid}" in r.stdout and f"report: job {rid}" in r.stdout
    assert (tmp_path / "logs").is_dir()


def test_array_task_checkpoints_on_term_and_requeues(tmp_path):
    """sweep_array.sbatch as Slurm runs an array task (SLURM_* set, a fake scontrol):
    TERM to the batch script reaches mpigran through the driver, the run writes its
    checkpoint, the script exits 143 and requeues its task; the lock is released."""
    bin_ = tmp_path / "bin"
    bin_.mkdir()
    calls = tmp_path / "scontrol.calls"
    (bin_ / "scontrol").write_text(f'#!/bin/sh\necho "$@" >> {calls}\n')
    (bin_ / "scontrol").chmod(0o755)
    root = tmp_path / "s"
    # a relaxation that would run for minutes: it is stopped long before
    args = TINY + ["--nu", "0.8", "--out", str(root), "--set", "stages.1.ke_threshold=1e-40",
                   "--set", "stages.1.max_steps=50000000"]
    env = _env(PATH=f"{bin_}:{os.environ['PATH']}",
               MPIGRAN_ENV=os.path.dirname(os.path.dirname(sys.executable)),
               SLURM_JOB_ID=901, SLURM_ARRAY_JOB_ID=900, SLURM_ARRAY_TASK_ID=0,
               SLURM_RESTART_COUNT=0)
    proc = subprocess.Popen(["bash", os.path.join(SLURM, "sweep_array.sbatch"),
                             "sweep_static", *args], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    p = _tiny_point(0.8)
    out = p.out(str(root))
    text = _term_in_stage_1(proc, os.path.join(out, "log.txt"))
    assert proc.returncode == 143, text
    assert calls.read_text().split() == ["requeue", "900_0"]
    assert os.path.isfile(os.path.join(out, "checkpoint.h5"))
    assert not LIB.finished(out, p.done) and not os.path.exists(os.path.join(out, "driver.lock"))
    (header, lines), = _log_runs(os.path.join(out, "driver.log"))
    assert "SLURM_ARRAY_TASK_ID=0" in header
    assert any("stopped by SIGTERM" in ln for ln in lines)
    assert "--point 0" in text and "stopped" in text


def test_a_parked_point_continues_on_another_machine(tmp_path, monkeypatch):
    """--park: a point stopped by SIGTERM leaves gzip copies of its checkpoint and run.h5
    beside the ledger; a driver with a new, empty sweep directory (another machine)
    continues the point from them, finishes it with the results and step count of a run
    never stopped, bit for bit, and deletes the copy. A copy whose commit is not the
    driver's is left alone."""
    from dataclasses import replace
    from mpigran import ledger
    if (ledger.git_commit() or "+dirty").endswith("+dirty"):
        pytest.skip("a parked point continues only on a clean, known commit of mpigran")
    ledger_dir = tmp_path / "data" / "study"
    slow = ["stages.1.ke_threshold=1e-40", "stages.1.max_steps=1500000"]
    sets = [a for o in slow for a in ("--set", o)]
    args = [*TINY, "--nu", "0.8", *sets, "--workers", "1", "--no-report"]
    p = replace(_tiny_point(0.8), overrides=[*_tiny_point(0.8).overrides, *slow])
    first = tmp_path / "a"
    proc = subprocess.Popen([sys.executable, DRIVER, *args, "--ledger", str(ledger_dir),
                             "--park", "--out", str(first)], cwd=ROOT, env=_env(),
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    text = _term_in_stage_1(proc, os.path.join(p.out(str(first)), "log.txt"), settle=1.0)
    assert proc.returncode == 143 and "parked in" in text, text
    parked = tmp_path / "data" / "parked" / "study" / p.name
    assert sorted(os.listdir(parked)) == ["checkpoint.h5.gz", "parked.json", "run.h5.gz"]
    meta = json.loads((parked / "parked.json").read_text())
    assert meta["step"] > 0 and meta["commit"] == ledger.git_commit()
    assert meta["scene_hash"] == ledger.scene_hash(p.scene_text())
    # --park-stopped makes the same copy from the stopped run directory, running nothing
    shutil.rmtree(parked)
    again = _driver(*args, "--ledger", str(ledger_dir), "--out", str(first), "--park-stopped")
    assert again.returncode == 0 and "parked in" in again.stdout, again.stdout + again.stderr
    assert json.loads((parked / "parked.json").read_text())["step"] == meta["step"]
    # ... but not while another driver holds the point
    lock = _write_lock(p.out(str(first)), host=socket.gethostname(), pid=os.getpid())
    held = _driver(*args, "--ledger", str(ledger_dir), "--out", str(first), "--park-stopped")
    assert held.returncode == 0 and LIB.HELD in held.stdout and "parked in" not in held.stdout
    os.unlink(lock)
    # a run directory whose own checkpoint is as far on keeps it, and a copy further on
    # than the directory's checkpoint is never replaced by it
    monkeypatch.setattr(LIB.LAUNCH, "ledger", str(ledger_dir))
    assert LIB.unpark_point(p, str(first)) is None
    ahead = dict(meta, step=meta["step"] + 10 ** 9)
    (parked / "parked.json").write_text(json.dumps(ahead))
    assert LIB.park_point(p, str(first)) is None
    assert json.loads((parked / "parked.json").read_text()) == ahead
    (parked / "parked.json").write_text(json.dumps(meta))
    assert not LIB._same_code(meta["commit"] + "+dirty", meta["commit"] + "+dirty")
    # a copy made by another commit is not continued here
    other = dict(meta, commit="0" * 40)
    (parked / "parked.json").write_text(json.dumps(other))
    note = LIB.unpark_point(p, str(tmp_path / "elsewhere"))
    assert "left alone" in note
    assert not os.path.exists(os.path.join(p.out(str(tmp_path / "elsewhere")), "checkpoint.h5"))
    (parked / "parked.json").write_text(json.dumps(meta))
    # another machine: an empty sweep directory, the same ledger
    second = _driver(*args, "--ledger", str(ledger_dir), "--out", str(tmp_path / "b"))
    assert second.returncode == 0, second.stdout + second.stderr
    assert "from its parked copy" in second.stdout and not parked.exists()
    (h1, _), = _log_runs(os.path.join(p.out(str(tmp_path / "b")), "driver.log"))
    assert "--restart" in h1
    # the same point never stopped
    whole = _driver(*args, "--ledger", str(tmp_path / "data2" / "study"),
                    "--out", str(tmp_path / "c"))
    assert whole.returncode == 0, whole.stdout + whole.stderr
    rec = ledger.read_point(ledger_dir / f"{p.name}.json")
    ref = ledger.read_point(tmp_path / "data2" / "study" / f"{p.name}.json")
    assert rec["steps"] == ref["steps"] and rec["scene_hash"] == ref["scene_hash"]
    assert ledger.compare_results(rec["results"], ref["results"]) == []


def test_ledger_points_are_done_on_any_machine(tmp_path):
    """A finished point writes its ledger file; a sweep into a new directory with the
    same ledger runs nothing, and its report is the run directories' report; a point
    whose file was made under another protocol, or of another scene, is run again."""
    ledger_dir = tmp_path / "data" / "study"
    args = [*TINY, "--nu", "0.80", "0.86", "--ledger", str(ledger_dir), "--workers", "1"]
    first = _driver(*args, "--out", str(tmp_path / "a"))
    assert first.returncode == 0, first.stderr
    files = sorted(os.listdir(ledger_dir))
    assert files == [f"{p.name}.json" for p in sorted(SWEEP.points(
        {"nu": (0.80, 0.86), "mu": (0.0,), "n_side": (6,), "seeds": (1,)}),
        key=lambda p: p.name)]
    again = _driver(*args, "--out", str(tmp_path / "b"))
    assert again.returncode == 0 and "2 of 2 points already finished" in again.stdout
    assert not os.path.isdir(tmp_path / "b" / files[0][:-5])   # nothing was run
    def body(root):       # the report without its list of inputs
        return [ln for ln in _summary(root).splitlines() if " run(s) from: " not in ln]
    assert body(tmp_path / "a") == body(tmp_path / "b")
    # a file of another protocol is stale: that point runs again (and is rewritten)
    path = ledger_dir / files[0]
    rec = json.loads(path.read_text())
    rec["protocol"] = rec["protocol"].replace("step_strain.", "step_strain.0")
    path.write_text(json.dumps(rec))
    third = _driver(*args, "--out", str(tmp_path / "c"), "--no-report")
    assert third.returncode == 0 and "1 of 2 points already finished" in third.stdout
    assert json.loads(path.read_text())["protocol"] != rec["protocol"]


def test_points_on_two_ranks_through_the_launcher(tmp_path):
    """--ranks 2 runs a point under the project's mpiexec; the results are one rank's,
    bit for bit; --workers x --ranks beyond the cores is refused in one line."""
    from mpigran.io import open_run
    one = _driver(*TINY, "--nu", "0.86", "--out", str(tmp_path / "one"), "--no-report",
                  "--workers", "1")
    two = _driver(*TINY, "--nu", "0.86", "--out", str(tmp_path / "two"), "--no-report",
                  "--workers", "1", "--ranks", "2", "--set", "grains.n_side=8")
    assert one.returncode == 0 and two.returncode == 0, two.stdout + two.stderr
    name = os.listdir(tmp_path / "two")[0]
    run = open_run(tmp_path / "two" / name)
    assert run.attrs["ranks"] == 2
    serial = _driver(*TINY, "--nu", "0.86", "--out", str(tmp_path / "ser"), "--no-report",
                     "--workers", "1", "--set", "grains.n_side=8")
    assert serial.returncode == 0
    ref = open_run(tmp_path / "ser" / name)
    assert ref.attrs["ranks"] == 1 and run.results == ref.results
    cores = os.cpu_count()
    bad = _driver(*TINY, "--out", str(tmp_path / "bad"), "--workers", str(cores),
                  "--ranks", "2")
    lines = bad.stderr.strip().splitlines()
    assert bad.returncode == 2 and len(lines) == 1 and "exceed" in lines[0]


def test_max_steps_caps_both_relaxations_and_enters_the_scene_hash():
    """``--max-steps`` is part of the point's scene: both stages' caps in the resolved
    scene, so a ledger point made under another cap is not taken as done."""
    base = SWEEP.point(0.8, 0.0, 6, 1)
    capped = SWEEP.point(0.8, 0.0, 6, 1, max_steps=1234567)
    text = capped.scene_text()
    assert text.count("max_steps = 1234567") == 2
    assert "max_steps = 1234567" not in base.scene_text()
    assert capped.name == base.name
