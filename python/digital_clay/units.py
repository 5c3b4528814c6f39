"""Conversions used at the edges (plots, tables, the network API, messages); SI everywhere inside."""

import math

#: Pascals per psi.
PSI = 6894.757293168


def bound_text(x: float, up: bool) -> str:
    """A bound as a person reads it: six significant digits, rounded into the allowed range (a
    lower bound ``up``, an upper one down), so that no value it shows as allowed is refused."""
    def inside(text: str) -> bool:
        return float(text) >= x if up else float(text) <= x

    if not math.isfinite(x) or x == 0:
        return f"{x:g}"
    nearest = f"{x:.6g}"
    if inside(nearest):
        return nearest
    scale = 10.0 ** (5 - math.floor(math.log10(abs(x))))
    inward = f"{(math.ceil(x * scale) if up else math.floor(x * scale)) / scale:.6g}"
    return inward if inside(inward) else repr(x)
