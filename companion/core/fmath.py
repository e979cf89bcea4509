"""The math functions of the kernels, with the compiled kernels' results everywhere.

Compiled, ``math.sqrt(-1)`` is NaN, ``math.sin(inf)`` is NaN, ``math.exp``
overflows to inf and ``math.floor`` of NaN, inf or a number beyond int64 is
the integer -2**63 (what the x86 conversion gives). CPython raises
ValueError or OverflowError for the same inputs, so the plain-Python
fallback of a kernel would end in an exception where the compiled kernel
returns NaN and its caller reports a failed update. The kernels call these
names instead of ``math``'s: with numba they *are* ``math``'s functions
(the compiled code is unchanged); without it they are guarded to give what
the compiled code gives.
"""

from __future__ import annotations

import math

from companion.core.jit import HAVE_NUMBA

INT64_MIN = -(2**63)
_INT64_BOUND = 9223372036854775808.0  # 2**63

if HAVE_NUMBA:
    floor = math.floor
    sqrt = math.sqrt
    sin = math.sin
    cos = math.cos
    exp = math.exp
    expm1 = math.expm1
    atan2 = math.atan2
else:

    def floor(a: float) -> int:
        """floor(a) as an int64: -2**63 for NaN, inf and beyond int64."""
        if not -_INT64_BOUND <= a < _INT64_BOUND:
            return INT64_MIN
        return math.floor(a)

    def sqrt(a: float) -> float:
        """sqrt(a); NaN for a < 0."""
        return math.sqrt(a) if a >= 0.0 else math.nan

    def sin(a: float) -> float:
        """sin(a); NaN for an infinite or NaN a."""
        return math.sin(a) if math.isfinite(a) else math.nan

    def cos(a: float) -> float:
        """cos(a); NaN for an infinite or NaN a."""
        return math.cos(a) if math.isfinite(a) else math.nan

    def exp(a: float) -> float:
        """exp(a); inf where it overflows."""
        try:
            return math.exp(a)
        except OverflowError:
            return math.inf

    def expm1(a: float) -> float:
        """exp(a) - 1; inf where it overflows."""
        try:
            return math.expm1(a)
        except OverflowError:
            return math.inf

    def atan2(y: float, x: float) -> float:
        """atan2(y, x) (CPython's already matches for NaN and inf)."""
        return math.atan2(y, x)


def trunc_int(a: float) -> int:
    """int(a) toward zero as an int64: -2**63 for NaN, inf and beyond int64."""
    if not -_INT64_BOUND <= a < _INT64_BOUND:
        return INT64_MIN
    return int(a)


if HAVE_NUMBA:
    trunc_int = int
