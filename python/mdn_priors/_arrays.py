"""Arrays handed to the Rust side (python/src/arrays.rs reads them without a copy).

The rule (docs/python.md): a C-contiguous float64 array is passed as it is, as a read-only
view; any other real numeric input (float32, integers, lists, a non-contiguous view) is
converted to a C-contiguous float64 copy; booleans, complex numbers, strings and objects are
refused with a TypeError naming the argument; a wrong shape is a ValueError naming the shape
wanted. NaN and infinities are refused on the Rust side, naming the row.
"""

import numpy as np


def _real(name, x, dtype):
    a = np.asarray(x)
    if a.dtype.kind not in "fiu":
        raise TypeError(
            f"{name} must hold real numbers (float or int), got dtype {a.dtype}"
        )
    return np.ascontiguousarray(a, dtype=dtype)


def pairs(name, x, n=None):
    """`x` as an (n, 2) C-contiguous float64 array (a single pair (2,) becomes (1, 2))."""
    a = _real(name, x, np.float64)
    if a.ndim == 1 and a.shape == (2,):
        a = a.reshape(1, 2)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{name} must have shape (n, 2), got {a.shape}")
    if n is not None and a.shape[0] != n:
        raise ValueError(f"{name} has {a.shape[0]} rows, {n} wanted")
    return a


def ids(name, x, n):
    """`x` as an (n,) int64 array of ids."""
    a = np.asarray(x)
    if a.dtype.kind not in "iu":
        raise TypeError(f"{name} must hold integers, got dtype {a.dtype}")
    a = np.ascontiguousarray(a, dtype=np.int64)
    if a.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {a.shape}")
    return a


def point(name, x):
    """`x` as a pair of Python floats."""
    a = _real(name, x, np.float64)
    if a.shape != (2,):
        raise ValueError(f"{name} must be a pair (x, y), got shape {a.shape}")
    return (float(a[0]), float(a[1]))
