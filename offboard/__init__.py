"""The companion (offboard) GP-MPC process: link, filter, reference, MPC (docs/offboard.md)."""
import os

BLAS_THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")


def one_blas_thread() -> None:
    """One BLAS/OpenMP thread for this process and its reference worker, unless the user set one.

    Must run before numpy is imported. The mission reference's least-squares solves give other
    last bits with another thread count (measured: the 8 m/s lemniscate's arrays differ between
    1 thread and the default on 2 cores), so without it a flight would depend on the machine's
    cores and on whether the reference was built in the worker or in this process. The MPC and
    the filter are single-threaded anyway."""
    for var in BLAS_THREAD_VARS:
        os.environ.setdefault(var, "1")
