"""Tick placement shared by the figures."""

from __future__ import annotations

import math


def few_symlog_ticks(ax, linthresh: float, most: int = 6) -> None:
    """About `most` labelled ticks on a symlog y axis: 0 and a power of ten every k decades each
    side, none in the decade next to the linear part (its labels would sit on the 0's). Matplotlib
    puts one at every decade, which overlap when values span twenty of them (an energy that went to
    −1e11 J beside passive rollouts at 0)."""
    from matplotlib.ticker import FixedLocator, NullLocator

    low, high = ax.get_ylim()
    first = math.floor(math.log10(linthresh)) + 1            # the decade next to the linear part
    sides = [(sign, math.floor(math.log10(extent))) for sign, extent in ((-1, -low), (1, high))
             if extent > 10 ** first]
    decades = sum(top - first for _, top in sides)
    step = max(1, math.ceil(decades / most))
    ticks = [0.0] + [sign * 10.0 ** k for sign, top in sides for k in range(top, first, -step)]
    ax.yaxis.set_major_locator(FixedLocator(sorted(ticks)))
    ax.yaxis.set_minor_locator(NullLocator())
