"""Keep inference on the cores it is given.

numpy's BLAS starts its own thread pool, sized to the machine; on a small
host that pool fights the control loop for cores, and a matrix-vector
product of this size gains little from it anyway. ``limit_threads`` caps
torch's pool and every BLAS library loaded in the process (found in
/proc/self/maps, set through its exported ``*set_num_threads*`` symbol).
"""
from __future__ import annotations

import contextlib
import ctypes
import logging
import os

import torch

log = logging.getLogger("decompgrind.lcfa")

_BLAS_SETTERS = ("openblas_set_num_threads", "scipy_openblas_set_num_threads64_",
                 "scipy_openblas_set_num_threads_64_", "scipy_openblas_set_num_threads",
                 "openblas_set_num_threads64_", "MKL_Set_Num_Threads", "mkl_set_num_threads")


def _loaded_blas_libraries() -> list[str]:
    try:
        with open("/proc/self/maps") as fh:
            paths = {line.split()[-1] for line in fh if ".so" in line}
    except OSError:
        return []
    return sorted(p for p in paths if "blas" in os.path.basename(p).lower() or "mkl_rt" in p)


def _blas_setters() -> list[tuple[str, object, object]]:
    """(library:symbol, setter, getter or None) for every loaded BLAS."""
    import numpy  # noqa: F401  (load numpy's BLAS so that it is found and capped)
    found = []
    for path in _loaded_blas_libraries():
        try:
            lib = ctypes.CDLL(path)
        except OSError:
            continue
        for name in _BLAS_SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                getter = getattr(lib, name.replace("set_", "get_").replace("Set_", "Get_"), None)
                found.append((f"{os.path.basename(path)}:{name}", setter, getter))
                break
    return found


def limit_threads(n: int) -> dict:
    """Cap torch's and every loaded BLAS's thread pool at ``n``; returns what was set."""
    torch.set_num_threads(n)
    done = []
    for name, setter, _getter in _blas_setters():
        setter(ctypes.c_int(n))
        done.append(name)
    return {"torch_threads": torch.get_num_threads(), "blas": done}


@contextlib.contextmanager
def threads_limited(n: int):
    """``limit_threads`` for a while (tests, benchmarks inside a bigger process)."""
    before_torch = torch.get_num_threads()
    before_blas = [(setter, getter()) for _name, setter, getter in _blas_setters() if getter is not None]
    limit_threads(n)
    try:
        yield
    finally:
        torch.set_num_threads(before_torch)
        for setter, count in before_blas:
            setter(ctypes.c_int(count))


def pin(cpus: list[int]) -> list[int]:
    """Restrict this process to ``cpus`` (empty: leave it); returns the affinity in force."""
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
        except OSError as exc:
            log.warning("cpu affinity %s refused: %s", cpus, exc)
    return sorted(os.sched_getaffinity(0))
