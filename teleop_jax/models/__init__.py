"""Learned channel: networks, base learners, metrics (plain arrays in, arrays out)."""
