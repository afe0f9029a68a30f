"""The only code that reads, writes or removes files: stores, artifacts, manifests, atomic writes,
plain reads (`files`). Elsewhere only existence checks and folder listings, and the simulator's own
TOML reads (`sim/params.py`: the simulator sits beside io, imports nothing of it)."""
