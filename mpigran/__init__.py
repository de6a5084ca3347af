"""mpigran: 2D discrete-element simulation of frictional polydisperse disks between rigid
rough walls, periodic in x, with numba kernels and MPI strip decomposition."""
__version__ = "0.1.0"

from ._cache import configure as _configure_kernel_cache, kernel_cache_dir

# before any kernel module (and so numba's cache locator) sees it: the compiled kernels
# live in a directory named by a hash of their sources (see _cache.py)
_configure_kernel_cache()


def __getattr__(name):
    # the notebook API, imported on first use so that `import mpigran` stays light
    if name in ("load_scene", "parse_scene", "run", "open_run"):
        from . import api
        return getattr(api, name)
    raise AttributeError(name)
