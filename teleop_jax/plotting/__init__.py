"""matplotlib only: arrays in, figures out (Agg backend, no screen needed)."""
