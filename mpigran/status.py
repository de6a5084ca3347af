"""``mpigran status DIR``: what a run is doing, or how it ended, from its status.json.

Reads only the live files (``io.live``): it never opens run.h5 while the run holds it,
so it works from any process on any host that sees the directory.
"""
import os
import time

from .io import InputError, open_run
from .io.live import duration, read_status, verdict, stale_after

EXIT = {"running": 0, "finished": 0, "stopped": 3, "failed": 4, "dead": 5}


_age = duration


def _fmt(v):
    if isinstance(v, float):
        return f"{v:.6g}"
    return str(v)


def _row_text(row):
    keys = ("step", "time", "strain", "nu", "Z", "Z_nr", "N", "sigma", "kinetic_energy")
    return " ".join(f"{k}={_fmt(row[k])}" for k in keys if k in row)


def _restart_cmd(status):
    ckpt = status.get("checkpoint")
    if not ckpt:
        return None
    ranks = int(status.get("ranks", 1))
    launch = f"mpiexec -n {ranks} " if ranks > 1 else ""
    return f"{launch}mpigran run --restart {ckpt['path']}"


def describe(out_dir, now=None):
    """(text, verdict) of the run in ``out_dir``."""
    status = read_status(out_dir)
    if status is None:
        if not os.path.isfile(os.path.join(out_dir, "run.h5")):
            raise InputError(out_dir, "not a run directory (no status.json, no run.h5)")
        # a run from before live status: run.h5 tells what it finished
        run = open_run(out_dir)
        n = len(run.series.get("step", []))
        res = ", ".join(run.results) or "none"
        return (f"{out_dir}: no status.json (a run made before live status); run.h5 has "
                f"{n} series rows, results {res}"), "finished" if run.results else "stopped"
    now = time.time() if now is None else now
    state = verdict(status, now)
    stages = status.get("stages", [])
    i = int(status.get("stage_index", 0))
    head = (f"{out_dir}: {state} — {status.get('name')} ({status.get('grains')} grains, "
            f"{status.get('ranks')} rank(s), host {status.get('host')}, pid "
            f"{status.get('pid')}), "
            + (f"ended {_age(now - status.get('heartbeat', now))} ago" if state in
               ("finished", "stopped", "failed") else
               f"heartbeat {_age(now - status.get('heartbeat', now))} ago"))
    lines = [head]
    if i < len(stages):
        total = int(status.get("stage_total", 0))
        done = int(status.get("stage_steps", 0))
        crit = status.get("stage_ends_on_criterion")
        pct = 100.0 * done / total if total else 0.0
        rate = status.get("rate")
        eta = status.get("eta_s")
        txt = (f"  stage {i + 1}/{len(stages)} {stages[i]}: step {status.get('step'):,} "
               f"(stage {done:,} of {'at most ' if crit else ''}{total:,}, {pct:.1f}%)")
        if rate is not None and rate == rate and rate > 0:
            txt += f", {rate:,.0f} steps/s"
        if eta is not None and state == "running":
            txt += f", ETA {'<= ' if crit else ''}{_age(eta)}"
        lines.append(txt)
    else:
        lines.append(f"  all {len(stages)} stages done at step {status.get('step'):,}, "
                     f"{status.get('rows', 0)} series rows, wall time "
                     f"{_age(status.get('heartbeat', now) - status.get('started', now))}")
    if status.get("last_row"):
        lines.append("  last row: " + _row_text(status["last_row"]))
    for name, res in status.get("results", {}).items():
        lines.append(f"  {name}: " + ", ".join(f"{k}={_fmt(v)}" for k, v in res.items()))
    cmd = _restart_cmd(status)
    if state == "stopped":
        lines.append(f"  {status.get('message') or 'stopped'}; continue with: {cmd}"
                     if cmd else f"  {status.get('message') or 'stopped'}; no checkpoint")
    elif state == "failed":
        lines.append(f"  error: {status.get('message')}")
        if cmd:
            lines.append(f"  last good checkpoint at step {status['checkpoint']['step']:,}: "
                         f"{cmd}")
    elif state == "dead":
        why = ("its process is gone" if status.get("host") == _host() else
               f"no heartbeat for more than {_age(stale_after(status))}")
        lines.append(f"  the run is not running: {why} (killed, or its node failed)")
        lines.append(f"  last good checkpoint at step {status['checkpoint']['step']:,}; "
                     f"continue with: {cmd}" if cmd else
                     "  no checkpoint was written: run the scene again")
    return "\n".join(lines), state


def _host():
    import socket
    return socket.gethostname()
