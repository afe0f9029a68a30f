"""Operator forces, delay profiles and noise for the simulator."""

from . import forces, profiles
from .forces import parse_force_spec, random_mixture, random_spline
from .profiles import (band_limited_noise, constant_delay, delay_from_array, held_drive, jitter_delay, make_drive,
                       no_noise, trajectory_draw_keys)

__all__ = ["forces", "profiles", "parse_force_spec", "random_mixture", "random_spline",
           "band_limited_noise", "constant_delay", "delay_from_array", "held_drive", "jitter_delay", "make_drive",
           "no_noise", "trajectory_draw_keys"]
