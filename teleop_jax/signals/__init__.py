"""Operator forces, delay profiles and noise for the simulator."""

from . import forces, profiles
from .forces import parse_force_spec, random_mixture, random_spline
from .profiles import band_limited_noise, constant_delay, delay_from_array, jitter_delay, make_drive, no_noise

__all__ = ["forces", "profiles", "parse_force_spec", "random_mixture", "random_spline",
           "band_limited_noise", "constant_delay", "delay_from_array", "jitter_delay", "make_drive", "no_noise"]
