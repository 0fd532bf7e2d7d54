"""The array namespace of Koi's pure math (guidance, the sim's step, the MPC), written once against
the array API and run on plain floats (one fish: the services), numpy (batches in analysis, the
MPC) or torch (thousands of fish, training).

`array_namespace(*arrays)` is numpy itself when every argument is a numpy array: numpy 2
implements the array API functions this code uses in its main namespace, and calling them
directly skips array_api_compat's wrappers and checks, which cost more than the arithmetic on one
fish's arrays. Plain Python numbers get `SCALAR`; anything else (torch tensors, a mix) gets
array_api_compat's namespace.

`SCALAR` is the same few functions on plain Python floats, for code written with operators and
these functions only (guidance's observation of one fish, with `bezier.evaluate_local`; the
surrogate step and its effects): for one fish a float costs a fraction of a size-1 array's numpy call,
and the equations stay written once. numpy's main namespace took a guidance observation from
0.9 ms to 0.2 ms; plain floats throughout (`task.observe` and the sim's `effects.advance` given
floats, as `Follower` and `SurrogateFish` do) to 0.07 ms, and a surrogate step from 35 us to 4 us.
"""

from __future__ import annotations

import math
import sys

import numpy as np
from array_api_compat import array_namespace as _compat_namespace


def array_namespace(*arrays):
    """numpy for numpy arrays, SCALAR for plain Python floats (and ints, bools), else
    array_api_compat's namespace for the arrays (remembered per array type when they share one)."""
    if len(arrays) == 1:  # the common call: one array's namespace
        kind = type(arrays[0])
        if kind is np.ndarray:
            return np
        if kind is float or kind is int or kind is bool:
            return SCALAR
    for a in arrays:
        if type(a) is not np.ndarray:
            break
    else:
        return np
    for a in arrays:
        if type(a) not in _PLAIN:
            break
    else:
        return SCALAR
    kind = type(arrays[0])
    for a in arrays:
        if type(a) is not kind:
            return _compat_namespace(*arrays)
    ns = _BY_TYPE.get(kind)
    if ns is None:
        ns = _BY_TYPE[kind] = _compat_namespace(*arrays)
    return ns


_PLAIN = (float, int, bool)
_BY_TYPE: dict = {}
"""array_api_compat's namespace of each array type seen (torch.Tensor: array_api_compat.torch): a
type's namespace does not change, and asking array_api_compat again was 8 % of an eager batched
env step's time under cProfile (28 asks a step)."""


def windows(a, width: int, step: int = 1):
    """A read-only view [len(a) - (width - 1) * step, width] of the 1-D array a (numpy or torch):
    row r is a[r], a[r + step], ..., a[r + (width - 1) * step]. No copy: indexing its rows reads
    runs of a."""
    n = a.shape[0] - (width - 1) * step
    if n < 1:
        raise ValueError(f"{a.shape[0]} values hold no window of {width} at step {step}")
    span = (width - 1) * step + 1
    if isinstance(a, np.ndarray):
        return np.lib.stride_tricks.sliding_window_view(a, span)[:, ::step]
    return a.unfold(0, span, 1)[:, ::step]  # torch (unfold, unlike as_strided, compiles)


def compiling() -> bool:
    """Whether torch.compile is tracing this call (False where torch is not even imported: the
    services on floats). Code may then write the same result in the form a compiled loop runs fastest."""
    torch = sys.modules.get("torch")
    return torch is not None and torch.compiler.is_compiling()


def dtype_of(a):
    """a's dtype, or `float` for a plain Python number (SCALAR's astype takes it)."""
    return float if type(a) in _PLAIN else a.dtype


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

    @staticmethod
    def zeros_like(x):
        return type(x)(0)  # an int's is 0, a float's 0.0

    @staticmethod
    def astype(x, dtype):
        return dtype(x)

    @staticmethod
    def stack(values, axis=-1):
        return list(values)

    @staticmethod
    def argmin(values, axis=-1):
        return values.index(min(values))  # the first of equal minima, as numpy's

    @staticmethod
    def min(values, axis=-1):
        return min(values)

    sqrt = staticmethod(math.sqrt)
    sin = staticmethod(math.sin)
    cos = staticmethod(math.cos)
    exp = staticmethod(math.exp)
    atan2 = staticmethod(math.atan2)
    abs = staticmethod(abs)
    round = staticmethod(round)  # half to even, as numpy's
    int64 = int


SCALAR = _Scalars()
"""The scalar namespace (see the module docstring)."""
