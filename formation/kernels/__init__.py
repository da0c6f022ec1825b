"""Compiled planning kernels (numba, nopython): robot-box clearance, the barrier and CBF-QP
controllers' step, and the whole edge prediction with its costs, arrays in and arrays out.

Importing the package first points numba's cache at a folder of its own (see `_cache`)."""

import numpy as np
from numpy.typing import NDArray

from formation.kernels import _cache

_cache.configure()


def arg(a: object) -> NDArray[np.float64]:
    """A caller's array as the kernels take it: float64, C order, writeable (a copy only where it is
    not). One array type per argument, so that a kernel compiled (or loaded) once serves every call:
    a read-only or strided array would be a new type, compiled anew on its first call."""
    out: NDArray[np.float64] = np.require(a, np.float64, ("C", "W"))
    return out
