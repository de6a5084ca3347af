"""A run read while it runs (SPEC §8 "Live runs"): open_run and `mpigran status` on a
running, finished, SIGTERM-stopped and SIGKILLed run; progress lines off a terminal; the
live series never yields a torn row."""
import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mpigran.io import open_run, LiveRun
from mpigran.io.live import LiveSeries, read_live_series, verdict, write_status, SERIES
from mpigran import ledger
from mpigran.status import describe
from mpigran.cli import main as cli_main

from scenes import compacted_layer, write_scene

TIMEOUT = 600.0      # generous: the first run of a fresh cache compiles the kernels


def _scene(tmp_path, steps, checkpoint_every=0):
    scene = compacted_layer("live", 0.84, n_side=12, series_every=50,
                            compact="speed = 0.2", stages=f"""
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = {steps}
""")
    if checkpoint_every:
        scene = scene.with_overrides([f"output.checkpoint_every={checkpoint_every}"])
    return write_scene(tmp_path / "live.toml", scene)


def _start(scene, out, *extra):
    err = open(os.path.join(os.path.dirname(out), "stderr.txt"), "w")
    outf = open(os.path.join(os.path.dirname(out), "stdout.txt"), "w")
    proc = subprocess.Popen([sys.executable, "-m", "mpigran", "run", str(scene), "--out",
                             str(out), *extra], stdout=outf, stderr=err)
    return proc


def _wait_for(cond, proc, what):
    t0 = time.monotonic()
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"the run ended (exit {proc.returncode}) before {what}")
        if time.monotonic() - t0 > TIMEOUT:
            proc.kill()
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _live_rows(out):
    got = read_live_series(os.path.join(out, SERIES))
    return got[1] if got else 0


def test_a_running_run_is_read_twice_and_every_row_is_the_finished_files(tmp_path):
    out = tmp_path / "run"
    # long enough to read twice while it runs on a fast machine: 144 grains x 4e5 steps
    proc = _start(_scene(tmp_path, 400_000), out)
    try:
        _wait_for(lambda: _live_rows(out) >= 520, proc, "the shear stage's rows")
        first = open_run(out)
        assert isinstance(first, LiveRun) and first.state == "running"
        assert "0_compact" in first.results           # the stage done so far
        text, state = describe(str(out))
        assert state == "running" and "stage 2/2 shear_cvbc" in text
        n1 = len(first.series["step"])
        _wait_for(lambda: _live_rows(out) >= n1 + 200, proc, "more rows")
        second = open_run(out)
        assert second.state == "running"
        n2 = len(second.series["step"])
        assert n2 > n1
        assert proc.wait(timeout=TIMEOUT) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    done = open_run(out)
    assert not isinstance(done, LiveRun) and done.status["state"] == "finished"
    for k, v in done.series.items():
        for live, n in ((first, n1), (second, n2)):
            assert np.array_equal(live.series[k], v[:n], equal_nan=True), k
    assert set(done.results) == {"0_compact", "1_shear_cvbc"}
    assert done.final and done.snapshots == []
    text, state = describe(str(out))
    assert state == "finished" and "all 2 stages done" in text


def test_status_of_a_sigterm_stopped_and_a_killed_run(tmp_path, capsys):
    runs = {}
    for how in ("term", "kill"):
        d = tmp_path / how
        d.mkdir()
        out = d / "run"
        proc = _start(_scene(d, 10_000_000, checkpoint_every=2000), out)
        try:
            _wait_for(lambda: os.path.isfile(out / "checkpoint.h5") and
                      _live_rows(out) >= 200, proc, "a checkpoint")
            os.kill(proc.pid, signal.SIGTERM if how == "term" else signal.SIGKILL)
            rc = proc.wait(timeout=TIMEOUT)      # reaped: its pid is gone
        finally:
            if proc.poll() is None:
                proc.kill()
        runs[how] = (out, rc)
    out, rc = runs["term"]
    assert rc == 143
    text, state = describe(str(out))
    assert state == "stopped"
    assert f"mpigran run --restart {out / 'checkpoint.h5'}" in text
    assert cli_main(["status", str(out)]) == 3
    stopped = open_run(out)                 # run.h5 was closed: readable as a file
    assert not isinstance(stopped, LiveRun)

    out, rc = runs["kill"]
    assert rc == -signal.SIGKILL
    text, state = describe(str(out))
    assert state == "dead" and "its process is gone" in text
    status = json.load(open(out / "status.json"))
    ckpt = status["checkpoint"]
    assert ckpt["path"] == str(out / "checkpoint.h5") and ckpt["step"] > 0
    assert f"step {ckpt['step']:,}" in text and "mpigran run --restart" in text
    assert cli_main(["status", str(out)]) == 5
    dead = open_run(out)                    # the series up to the last complete row
    assert isinstance(dead, LiveRun) and dead.state == "dead"
    assert len(dead.series["step"]) >= 200
    capsys.readouterr()


def test_progress_lines_off_a_terminal_and_stage_results_on_stdout(tmp_path):
    out = tmp_path / "run"
    every = 0.5
    proc = _start(_scene(tmp_path, 300_000), out, "--progress-every", str(every))
    assert proc.wait(timeout=TIMEOUT) == 0
    err = (tmp_path / "stderr.txt").read_text().splitlines()
    lines = [ln for ln in err if " progress: " in ln]
    status = json.load(open(out / "status.json"))
    wall = status["heartbeat"] - status["started"]
    # one line per interval (the first after `every`), at outputs: at most wall/every
    assert 2 <= len(lines) <= wall / every + 1, (len(lines), wall)
    for ln in lines:
        for key in ("stage ", "step ", "steps/s", "ETA", "nu=", "Z=", "N="):
            assert key in ln, (key, ln)
    log = (out / "log.txt").read_text()
    assert all(ln in log for ln in lines)
    stdout = (tmp_path / "stdout.txt").read_text().splitlines()
    assert [ln.split(": ")[1].split(" done")[0] for ln in stdout] == \
        ["stage 0 compact", "stage 1 shear_cvbc"]
    assert "sigma_mean=" in stdout[1]


def test_live_series_cuts_torn_and_bad_rows(tmp_path):
    path = str(tmp_path / SERIES)
    live = LiveSeries(path, ["step", "x"], ["i", "f"])
    for k in range(5):
        live.append({"step": 100 * k, "x": 0.1 * k})
    live.close()
    cols, n = read_live_series(path)
    assert n == 5 and cols["step"].tolist() == [0, 100, 200, 300, 400]
    assert cols["x"].tolist() == [0.1 * k for k in range(5)]
    size = os.path.getsize(path)
    rec = 3 * 8
    with open(path, "ab") as f:          # half a record: a row being written
        f.write(b"\x01" * (rec // 2))
    assert read_live_series(path)[1] == 5
    with open(path, "r+b") as f:         # a stale page: a whole record of zeros
        f.truncate(size)
        f.seek(size - 2 * rec)
        f.write(b"\x00" * rec)
    cols, n = read_live_series(path)
    assert n == 3 and cols["step"].tolist() == [0, 100, 200]
    # a restart keeps the rows up to its checkpoint and appends after them
    again = LiveSeries(path, ["step", "x"], ["i", "f"], keep_rows=2)
    again.append({"step": 999, "x": -1.0})
    again.close()
    cols, n = read_live_series(path)
    assert cols["step"].tolist() == [0, 100, 999]


def test_verdict_of_a_run_on_another_host(tmp_path):
    base = {"state": "running", "host": "node-elsewhere", "pid": 1,
            "heartbeat_interval": 5.0}
    now = time.time()
    assert verdict({**base, "heartbeat": now - 30.0}, now) == "running"
    # ten heartbeat intervals, at least two minutes, without a heartbeat: dead
    assert verdict({**base, "heartbeat": now - 119.0}, now) == "running"
    assert verdict({**base, "heartbeat": now - 121.0}, now) == "dead"
    assert verdict({**base, "heartbeat_interval": 60.0, "heartbeat": now - 500.0},
                   now) == "running"
    for state in ("finished", "stopped", "failed"):
        assert verdict({**base, "state": state, "heartbeat": 0.0}, now) == state
    write_status(str(tmp_path), {**base, "heartbeat": now - 1e4, "name": "x",
                                 "stages": ["relax"], "stage_index": 0, "step": 10,
                                 "checkpoint": None})
    text, state = describe(str(tmp_path), now)
    assert state == "dead" and "no heartbeat for more than" in text
    assert "no checkpoint was written" in text


def test_restart_rewrites_the_live_series_to_the_checkpoint(tmp_path):
    """A run stopped mid-way and restarted: series.live holds exactly run.h5's rows."""
    from mpigran.domain import self_world
    from mpigran.simulation import Simulation
    scene = compacted_layer("live_restart", 0.84, n_side=8, series_every=50,
                            compact="speed = 0.2", stages="""
[[stages]]
type = "shear_cvbc"
velocity = 0.01
steps = 3000
""")
    sim = Simulation(scene, tmp_path, world=self_world(), progress=False)
    assert sim.run(until_step=sim.engine.step + 1230) is False
    sim.close()
    first = json.load(open(tmp_path / "status.json"))
    assert first["state"] == "stopped"
    rows_cut = read_live_series(str(tmp_path / SERIES))[1]
    again = Simulation(None, None, world=self_world(), progress=False,
                       restart=str(tmp_path / "checkpoint.h5"))
    assert again.run()
    again.close()
    # the first attempt's wall time up to its checkpoint (written just before its last
    # status) is carried into the restart's status, so that the ledger's wall_s counts
    # both attempts
    end = json.load(open(tmp_path / "status.json"))
    span = first["heartbeat"] - first["started"]
    assert 0 < end["wall_before"] <= span
    assert ledger.record(tmp_path, "unit")["wall_s"] == pytest.approx(
        end["wall_before"] + end["heartbeat"] - end["started"], abs=2e-3)
    run = open_run(tmp_path)
    cols, n = read_live_series(str(tmp_path / SERIES))
    assert n == len(run.series["step"]) > rows_cut
    for k, v in run.series.items():
        assert np.array_equal(cols[k], v, equal_nan=True), k


@pytest.mark.parametrize("state", ["finished", "stopped"])
def test_status_json_of_an_ended_run_opens_run_h5(tmp_path, state):
    """open_run reads run.h5 once the status says the run ended (its writer closed it
    first), not the live files."""
    from mpigran.io import RunFile
    with RunFile.create(str(tmp_path / "run.h5"), "name = 'x'\n", 1, "0") as rf:
        rf.append_series({"step": 0, "nu": 0.5})
    write_status(str(tmp_path), {"state": state, "heartbeat": 0.0})
    run = open_run(tmp_path)
    assert not isinstance(run, LiveRun) and run.series["nu"].tolist() == [0.5]
