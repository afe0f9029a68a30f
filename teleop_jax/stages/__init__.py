"""The pipeline's stages as typed functions, one module per stage.

`teleop-jax demo` runs them in order into one run folder, `teleop-jax paper` runs the learning and
sweep stages and then its own, and each command (`generate`, `tune`, `train`, `verify`, `sweep`,
`paper`) is one stage behind its argument parser. A stage checks its outputs before any work
(`teleop_jax.io.atomic.check_output`), writes every file through the atomic writer, raises
`UserError` for a user's mistake and returns a dict of what it did. What differs between the two
learning recipes is a value (`teleop_jax.recipes`), looked up once, not a branch here.

Overwriting (the one rule of every command, see the README's "Outputs"): an output that exists is
only replaced with ``overwrite=True`` (``--overwrite``); the resumable stages (sweep, design, the
demo, a tuning study) continue their own earlier output instead, and ``fresh`` starts them over.
"""

STAGES = ("responses", "data", "tune", "train", "verify", "sweep", "paper")
