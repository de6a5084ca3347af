"""numba kernels over flat arrays: no MPI, no I/O, no Python objects."""
import sys


def loaded_variants():
    """How many compiled variants numba holds for this package's kernels, summed over
    them: the count grows whenever a kernel is compiled, or loaded from numba's cache,
    for a new type signature (``mpigran bench`` checks that none is in its timing)."""
    from numba.core.registry import CPUDispatcher
    seen = {}
    for name, mod in list(sys.modules.items()):
        if name.startswith(__name__ + ".") and mod is not None:
            for v in vars(mod).values():
                if isinstance(v, CPUDispatcher):
                    seen[id(v)] = len(v.overloads)
    return sum(seen.values())
