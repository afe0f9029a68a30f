"""Running sums that keep their rounding.

A float32 running sum of n terms drifts by about √n rounding units of its size: over a 60 s
rollout at 1 ms (60 000 steps) of an energy in the thousands of joules that is tens of
millijoules, enough for a passive loop to dip below zero in the record and for the passivity
controller's budgets to be off by as much. Kahan's compensated sum carries what each addition
rounded off into the next, so the error stays at a few units of the sum's own rounding,
whatever n is (Higham, *Accuracy and Stability of Numerical Algorithms*, 2nd ed., §4.3).
XLA keeps the compensation: it does not reassociate floating-point additions
(`tests/test_sim_physics.py` checks that the float32 sum stays at the float64 one).
"""

from __future__ import annotations


def add_compensated(total, error, term):
    """`total + term` in Kahan's compensated sum: `error` is the rounding carried from earlier
    additions (negated; zeros to start), and the new (total, error) is returned."""
    corrected = term - error
    new_total = total + corrected
    return new_total, (new_total - total) - corrected
