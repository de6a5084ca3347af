"""The compiled-kernel cache is keyed by all the kernel sources (mpigran/_cache.py): a
change to a called kernel in another file is never hidden by a caller's cached code."""
import os
import shutil
import subprocess
import sys
from pathlib import Path

import mpigran
from mpigran import _cache

PKG = Path(mpigran.__file__).resolve().parent

# A = loop.set_wall_forces calls B = exact.fix_value (another file); prints B's value
# of a fixed-point accumulator holding 3 (hi = 3 * 2^16), then the cache directory
PROBE = """
import numpy as np, mpigran
from mpigran.kernels.exact import FIX_HI, FIX_LEN
from mpigran.kernels.layout import NW, WFX
from mpigran.kernels.loop import set_wall_forces
W = np.zeros((2, NW))
accs = np.zeros((4, FIX_LEN), np.int64)
accs[0, 0] = 3 * int(FIX_HI)
set_wall_forces(W, accs)
print(mpigran.__file__)
print(mpigran.kernel_cache_dir())
print(repr(float(W[0, WFX])))
"""
B_OLD = "    return acc[0] / FIX_HI + acc[1] / FIX_LO\n"
B_NEW = "    return -(acc[0] / FIX_HI + acc[1] / FIX_LO)\n"


def _copy_package(dst):
    shutil.copytree(PKG, dst / "mpigran", ignore=shutil.ignore_patterns("__pycache__"))
    return dst / "mpigran"


def _probe(src, cache, cwd):
    env = {k: v for k, v in os.environ.items() if k != "NUMBA_CACHE_DIR"}
    env["PYTHONPATH"] = os.pathsep.join([str(src)] + [p for p in
                                          env.get("PYTHONPATH", "").split(os.pathsep) if p])
    env["XDG_CACHE_HOME"] = str(cache)
    r = subprocess.run([sys.executable, "-c", PROBE], capture_output=True, text=True,
                       env=env, cwd=cwd, timeout=300)
    assert r.returncode == 0, r.stderr
    path, cdir, value = r.stdout.strip().splitlines()[-3:]
    return Path(path), Path(cdir), float(value)


def test_changed_callee_in_another_file_is_recompiled(tmp_path):
    src, cache = tmp_path / "src", tmp_path / "cache"
    pkg = _copy_package(src)
    exact = pkg / "kernels" / "exact.py"
    text = exact.read_text()
    assert text.count(B_OLD) == 1, "exact.fix_value changed: update the probe's edit"

    path1, dir1, v1 = _probe(src, cache, tmp_path)
    assert path1.resolve().parent == pkg.resolve()   # the copy, not the editable install
    assert v1 == 3.0
    assert dir1.parent == cache / "mpigran"
    # the first run wrote numba's on-disk cache, for the caller too
    assert list(dir1.rglob("loop.set_wall_forces-*.nbi"))
    assert list(dir1.rglob("*.nbc"))

    exact.write_text(text.replace(B_OLD, B_NEW))     # B only: loop.py is untouched
    path2, dir2, v2 = _probe(src, cache, tmp_path)
    assert v2 == -v1, "a stale compiled caller was loaded"
    assert dir2 != dir1 and dir2.parent == dir1.parent
    assert dir1.is_dir()                             # the old cache was left in place


def test_cache_dir_is_keyed_by_the_kernel_sources(tmp_path):
    kern = tmp_path / "kernels"
    shutil.copytree(_cache.KERNELS, kern, ignore=shutil.ignore_patterns("__pycache__"))
    h = _cache.kernel_hash(kern)
    assert h == _cache.kernel_hash(_cache.KERNELS)
    f = kern / "exact.py"
    data = bytearray(f.read_bytes())
    data[-2] ^= 1                                    # one byte
    f.write_bytes(bytes(data))
    h2 = _cache.kernel_hash(kern)
    assert h2 != h
    env = {"XDG_CACHE_HOME": str(tmp_path / "c")}
    assert _cache.choose_cache_dir(h, env) != _cache.choose_cache_dir(h2, env)
    # a new file counts too
    (kern / "extra.py").write_text("")
    assert _cache.kernel_hash(kern) not in (h, h2)


def test_configure_is_idempotent(tmp_path):
    # default location; a second call and a child process's call (NUMBA_CACHE_DIR
    # inherited) keep the directory
    env = {"XDG_CACHE_HOME": str(tmp_path / "c")}
    d = _cache.configure(env)
    assert Path(d).parent == tmp_path / "c" / "mpigran" and Path(d).is_dir()
    assert env["NUMBA_CACHE_DIR"] == d
    assert _cache.configure(env) == d and env["NUMBA_CACHE_DIR"] == d
    assert _cache.configure({"NUMBA_CACHE_DIR": d}) == d
    # under a user's NUMBA_CACHE_DIR: one mpigran-<hash> level, not nested again
    user = tmp_path / "user"
    env = {"NUMBA_CACHE_DIR": str(user)}
    d = _cache.configure(env)
    assert Path(d).parent == user and Path(d).name.startswith("mpigran-")
    assert _cache.configure(env) == d
    # a directory chosen for other sources is replaced by its sibling for these
    stale = user / "mpigran-0123456789abcdef"
    assert _cache.configure({"NUMBA_CACHE_DIR": str(stale)}) == d


def test_unwritable_location_falls_back_to_tmp(tmp_path):
    blocker = tmp_path / "file"
    blocker.write_text("")                           # a file: no directory under it
    d = _cache.choose_cache_dir("0" * 16, {"XDG_CACHE_HOME": str(blocker)})
    import tempfile
    assert Path(d).is_relative_to(tempfile.gettempdir())


def test_this_process_uses_the_keyed_directory():
    import numba.core.config
    d = mpigran.kernel_cache_dir()
    assert Path(d).name.endswith(_cache.kernel_hash())
    assert os.environ["NUMBA_CACHE_DIR"] == d
    assert numba.core.config.CACHE_DIR == d
