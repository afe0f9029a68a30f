"""Affine expressions in the two unknown velocities of the implicit step.

An `Affine` is ``c + a·v_m + s·v_s`` with array or scalar coefficients. Evaluating the loop's
equations on `Affine` velocities gives every signal and both residuals as affine functions in one
pass; the coefficients that depend only on the parameters stay scalars, so this costs far less than
forward-mode differentiation with per-trajectory tangents. The built-in channels are affine in
their inputs (linear interpolation, linear maps), so the solve that follows is the exact implicit
step. Only addition, subtraction, negation, and multiplication or division by a non-`Affine` are
defined: anything nonlinear in the unknowns fails loudly.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any


@dataclass(frozen=True)
class Affine:
    c: Any
    a: Any = 0.0
    s: Any = 0.0

    @staticmethod
    def lift(value) -> "Affine":
        return value if isinstance(value, Affine) else Affine(value)

    def __add__(self, other):
        other = Affine.lift(other)
        return Affine(self.c + other.c, self.a + other.a, self.s + other.s)

    __radd__ = __add__

    def __neg__(self):
        return Affine(-self.c, -self.a, -self.s)

    def __sub__(self, other):
        return self + (-Affine.lift(other))

    def __rsub__(self, other):
        return Affine.lift(other) - self

    def __mul__(self, factor):
        if isinstance(factor, Affine):
            raise TypeError("a product of two unknowns is not affine")
        return Affine(self.c * factor, self.a * factor, self.s * factor)

    __rmul__ = __mul__

    def __truediv__(self, divisor):
        if isinstance(divisor, Affine):
            raise TypeError("division by an unknown is not affine")
        return Affine(self.c / divisor, self.a / divisor, self.s / divisor)

    def at(self, v_m, v_s):
        return self.c + self.a * v_m + self.s * v_s


def solve(master: Affine, slave: Affine):
    """The velocities (v_m, v_s) that zero both affine residuals, elementwise, by eliminating v_m
    (the master's own coefficient, mass / dt and up, is never near zero).

    Where the ports do not couple within the step (every channel with a delay: slave.a and
    master.s are exact zeros), this is v_s = −slave.c / slave.s and v_m = −master.c / master.a
    exactly, so neither side's velocity depends on the other side's numbers even at rounding level.
    Cramer's rule, (master.a·slave.c) / (master.a·slave.s), let the master's coefficient into the
    slave's velocity in the last bit, and the causality check, which asks for bit-identical
    prefixes, caught it under other compiler settings."""
    v_s = -(slave.c - slave.a * master.c / master.a) / (slave.s - slave.a * master.s / master.a)
    v_m = -(master.c + master.s * v_s) / master.a
    return v_m, v_s


def value(expression, v_m, v_s):
    return expression.at(v_m, v_s) if isinstance(expression, Affine) else expression
