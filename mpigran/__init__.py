"""mpigran: 2D discrete-element simulation of frictional polydisperse disks between rigid
rough walls, periodic in x, with numba kernels and MPI strip decomposition."""
__version__ = "0.1.0"
