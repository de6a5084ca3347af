"""Where numba keeps the compiled kernels: one directory per version of the kernel sources.

numba's on-disk cache checks each function against its own source file only, so a
kernel whose callee (in another file of ``mpigran/kernels``) changed would load machine
code that still holds the old callee. Naming the cache directory by a hash of all the
kernel sources (plus the numba and Python versions and the machine) makes any change
start from an empty directory. ``configure`` runs in ``mpigran/__init__.py``, before any
kernel module is imported; it must not import numba (``import mpigran`` stays light).
"""
import hashlib
import os
import re
import sys
from pathlib import Path

KERNELS = Path(__file__).resolve().with_name("kernels")
# a directory this module chose (inherited by a child process through NUMBA_CACHE_DIR)
_OURS = re.compile(r"^(mpigran|numba)-[0-9a-f]{16}$")
_chosen = None


def _numba_version():
    """numba's version without importing numba: from the imported module if a notebook
    imported it first, else from the name of its dist-info directory."""
    mod = sys.modules.get("numba")
    if mod is not None and getattr(mod, "__version__", None):
        return mod.__version__
    import importlib.util
    try:
        spec = importlib.util.find_spec("numba")
    except (ImportError, ValueError):
        spec = None
    if spec is None or not spec.origin:
        return ""
    site = os.path.dirname(os.path.dirname(spec.origin))
    try:
        names = os.listdir(site)
    except OSError:
        names = []
    found = sorted(n[len("numba-"):-len(".dist-info")] for n in names
                   if n.startswith("numba-") and n.endswith(".dist-info"))
    if len(found) == 1:
        return found[0]
    try:
        from importlib.metadata import version
        return version("numba")
    except Exception:
        return ""


def kernel_hash(kernels=KERNELS):
    """16 hex digits of sha256 over the names and bytes of ``kernels/*.py`` (sorted), the
    numba version, the Python version and the machine."""
    h = hashlib.sha256()
    for p in sorted(Path(kernels).glob("*.py")):
        data = p.read_bytes()
        h.update(b"%s\0%d\0" % (p.name.encode(), len(data)))
        h.update(data)
    if hasattr(os, "uname"):
        machine = os.uname().machine
    else:
        import platform
        machine = platform.machine()
    for s in (_numba_version(), sys.version, machine):
        h.update(s.encode() + b"\0")
    return h.hexdigest()[:16]


def _writable(path):
    """Create ``path`` and check a file can be written in it (as numba checks it,
    ``caching._CacheLocator.ensure_cache_path``; without importing tempfile)."""
    probe = os.path.join(path, f".probe-{os.getpid()}-{os.urandom(6).hex()}")
    try:
        os.makedirs(path, exist_ok=True)
        os.close(os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o600))
        os.unlink(probe)
        return True
    except OSError:
        return False


def choose_cache_dir(h, environ=os.environ):
    """The cache directory for kernel hash ``h``: ``$NUMBA_CACHE_DIR/mpigran-<h>`` if the
    user set NUMBA_CACHE_DIR, else ``${XDG_CACHE_HOME:-~/.cache}/mpigran/numba-<h>``; a
    directory under the system's temporary directory if that cannot be written. A
    NUMBA_CACHE_DIR that this function chose (for this or another hash) is not nested
    again: for this hash it is kept, for another its sibling for ``h`` is used."""
    user = environ.get("NUMBA_CACHE_DIR", "")
    if user:
        p = Path(os.path.abspath(user))
        m = _OURS.match(p.name)
        first = p.with_name(f"{m.group(1)}-{h}") if m else p / f"mpigran-{h}"
    else:
        base = environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
        first = Path(base) / "mpigran" / f"numba-{h}"
    if str(first) == user or _writable(first):
        return str(first)
    import tempfile
    who = os.getuid() if hasattr(os, "getuid") else "user"
    return str(Path(tempfile.gettempdir()) / f"mpigran-{who}" / f"numba-{h}")


def configure(environ=os.environ, kernels=KERNELS):
    """Choose the cache directory for the current kernel sources and point numba at it:
    NUMBA_CACHE_DIR for a numba not imported yet (and for child processes), and
    ``numba.core.config.CACHE_DIR`` if numba is already imported (its cache locator reads
    it when an ``@njit(cache=True)`` decorator runs, i.e. when a kernel module is
    imported). Idempotent. Returns the directory. (With another mapping than os.environ
    it only computes the directory and sets the mapping's NUMBA_CACHE_DIR.)"""
    global _chosen
    d = choose_cache_dir(kernel_hash(kernels), environ)
    environ["NUMBA_CACHE_DIR"] = d
    if environ is os.environ:
        config = sys.modules.get("numba.core.config")
        if config is not None:
            config.CACHE_DIR = d
        _chosen = d
    return d


def kernel_cache_dir():
    """The directory numba caches mpigran's compiled kernels in (chosen at import)."""
    return _chosen if _chosen is not None else configure()
