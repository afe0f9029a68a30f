"""Stage `verify`: evidence about a trained channel, and the channel in the closed loop."""

from __future__ import annotations

from pathlib import Path

from .. import recipes
from ..errors import UserError
from ..io.atomic import check_output
from ..recipes import suite


def verify(run_dir, *, data=None, out=None, quick: bool = False, rollouts: int | None = None,
           duration: float | None = None, extra_rollouts: int | None = None, extra_duration: float | None = None,
           seed: int = 0, trust: tuple | None = None, observer: bool = False,
           observer_pass_time: float | str | None = None, networks=None, overwrite: bool = False,
           quiet: bool = False) -> dict:
    """Evidence about a trained channel, and the channel in the closed loop beside the modified wave
    channel (with `observer`, also behind the held-noise observer, beside `observed-wave`); writes
    verify.json, verify.md and the figures into `out` (default: the run folder).
    `rollouts` × `duration` size the main closed-loop conditions, `extra_rollouts` × `extra_duration`
    the others (defaults by recipe, see `_sizes`). `observer_pass_time` [s] is the learned
    channel's behind the observer (None: observed-wave's), or ``"auto"``: chosen by
    `closed_loop.select_pass_time` on rollouts of seed `seed` + 1, not the report's own. `trust`
    replaces a causal run's own lateness range of its residual (`CausalChannel.with_trust`; None
    keeps it). How much of each side's residual to deploy is the run's deployment's choice
    (`teleop_jax.deploy`, `teleop-jax deploy`), reported as the channel `deployed`. `networks`: the packet networks of the packet-loss conditions, one
    condition each (None: `conditions.PACKET_LOSS`)."""
    for n in (rollouts, extra_rollouts):
        if n is not None and n < 1:
            raise UserError("rollouts / extra_rollouts must be >= 1")
    for d in (duration, extra_duration):
        if d is not None and not d > 0:
            raise UserError("duration / extra_duration must be > 0 s")
    if trust is not None:
        from ..learned.model import check_trust

        trust = check_trust(trust)
    out_dir = Path(out) if out else Path(run_dir)
    check_output(out_dir / "verify.json", overwrite=overwrite, what="verification")
    kw = dict(data=data, out=out_dir, quick=quick, sizes=(rollouts, duration, extra_rollouts, extra_duration),
              seed=seed, observer=suite.observer_setting(observer, observer_pass_time), quiet=quiet,
              networks=networks)
    recipe = recipes.of_run(run_dir)
    if not recipe.residual and trust is not None:
        raise UserError("trust applies to network-causal runs only (a paper-recipe run has no residual on a law)")
    return recipe.verify(run_dir, trust=trust, **kw)
