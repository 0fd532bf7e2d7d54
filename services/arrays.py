"""The array namespace of Koi's pure math (guidance, the sim's step, the MPC), written once against
the array API and run on numpy (one fish, the services) or torch (thousands, training).

`array_namespace(*arrays)` is numpy itself when every argument is a numpy array: numpy 2
implements the array API functions this code uses in its main namespace, and calling them
directly skips array_api_compat's wrappers and checks, which cost more than the arithmetic on one
fish's arrays. Anything else (torch tensors, a mix) gets array_api_compat's namespace.

`SCALAR` is the same few functions on plain Python floats, for code written with operators and
these functions only (the Newton refinements of guidance's geometry, with
`bezier.evaluate_floats`): for one fish a float costs a fraction of a size-1 array's numpy call,
and the equations stay written once. Both together took a guidance observation from 0.9 ms to
0.2 ms.
"""

from __future__ import annotations

import math

import numpy as np
from array_api_compat import array_namespace as _compat_namespace


def array_namespace(*arrays):
    """numpy for numpy arrays, else array_api_compat's namespace for the arrays."""
    for a in arrays:
        if type(a) is not np.ndarray:
            return _compat_namespace(*arrays)
    return np


class _Scalars:
    """The array-API functions of the per-fish math, on Python floats and bools."""

    @staticmethod
    def where(cond, a, b):
        return a if cond else b

    @staticmethod
    def ones_like(_x):
        return 1.0

    @staticmethod
    def minimum(a, b):
        return a if a <= b else b

    @staticmethod
    def maximum(a, b):
        return a if a >= b else b

    @staticmethod
    def clip(x, lo=None, hi=None):
        if lo is not None and x < lo:
            x = lo
        if hi is not None and x > hi:
            x = hi
        return x

    sqrt = staticmethod(math.sqrt)
    abs = staticmethod(abs)


SCALAR = _Scalars()
"""The scalar namespace (see the module docstring)."""
