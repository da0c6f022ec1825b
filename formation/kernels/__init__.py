"""Compiled planning kernels (numba, nopython): robot-box clearance, the barrier and CBF-QP
controllers' step, and the whole edge prediction with its costs, arrays in and arrays out.

Importing the package first points numba's cache at a folder of its own (see `_cache`)."""

from formation.kernels import _cache

_cache.configure()
