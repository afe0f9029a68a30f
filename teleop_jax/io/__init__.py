"""The only code that reads, writes or removes files: stores, run folders and artifacts, atomic writes,
plain reads (`files`). Elsewhere only existence checks and folder listings, and the simulator's own
TOML reads (`sim/params.py`: the simulator sits beside io, imports nothing of it)."""
