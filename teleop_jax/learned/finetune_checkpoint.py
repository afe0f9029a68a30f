"""Fine-tuning's checkpoint (`learned.finetune.run`): optimiser state, current and best
parameters, the iteration and the history in one `.npz`, written atomically, with a fingerprint of
the source run and the configuration (everything but `iterations`)."""

from __future__ import annotations

import hashlib
import json
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from ..errors import UserError
from ..io.atomic import save_npz
from ..io.files import read_npz

CHECKPOINT_FORMAT = "teleop-jax.finetune-checkpoint"


def fingerprint(source_manifest: bytes, cfg) -> str:
    """What a checkpoint must match: the source run (its manifest, hence every file's SHA-256) and
    the configuration without `iterations`."""
    settings = {k: v for k, v in cfg.as_dict().items() if k != "iterations"}
    return hashlib.sha256(source_manifest + json.dumps(settings, sort_keys=True).encode()).hexdigest()


def _save_checkpoint(path, state: dict, meta: dict) -> None:
    arrays = {}
    for group in ("params", "opt_state", "best_params"):
        for i, leaf in enumerate(jax.tree.leaves(state[group])):
            arrays[f"{group}/{i}"] = np.asarray(leaf)
    arrays["meta"] = np.array(json.dumps(meta, sort_keys=True))
    save_npz(path, arrays)


def read_checkpoint(path) -> tuple[dict, Any]:
    """(meta, a function of the templates {group: pytree} → the stored pytrees)."""
    try:
        z = read_npz(path, "checkpoint")
        meta = json.loads(str(z["meta"]))
    except (UserError, ValueError, KeyError) as err:
        raise UserError(f"checkpoint {path} cannot be read ({err}); pass --fresh to start over") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise UserError(f"{path} is not a fine-tuning checkpoint; pass --fresh to start over")

    def restore(templates: dict) -> dict:
        out = {}
        for group, template in templates.items():
            leaves, tree = jax.tree.flatten(template)
            stored = [z[f"{group}/{i}"] for i in range(len(leaves))]
            if len(stored) != len(leaves) or any(np.shape(a) != np.shape(b) for a, b in zip(stored, leaves)):
                raise UserError(f"checkpoint {path} does not fit this run's parameters; pass --fresh")
            out[group] = jax.tree.unflatten(tree, [jnp.asarray(a, jnp.result_type(b)) for a, b in zip(stored, leaves)])
        return out
    return meta, restore


def check_checkpoint(path, fingerprint_: str, cfg):
    """`read_checkpoint` of a checkpoint that must have been written for `fingerprint_`; one that
    was not is a `UserError` naming the settings that differ."""
    meta, restore = read_checkpoint(path)
    if meta.get("fingerprint") != fingerprint_:
        raise UserError(f"checkpoint {path} was written for another source run or configuration "
                        f"({_describe(meta.get('config', {}), cfg)}); pass --fresh to start over")
    return meta, restore


def _describe(stored: dict, cfg) -> str:
    mine = {k: v for k, v in cfg.as_dict().items() if k != "iterations"}
    diff = [f"{k} {stored.get(k)!r} there, {v!r} here" for k, v in mine.items() if stored.get(k) != v]
    return "; ".join(diff) if diff else "the source run differs"


def _checkpoint(path, params, opt_state, best_params, iteration, history, best, best_iteration, fp, cfg) -> None:
    if path is None:
        return
    meta = {"format": CHECKPOINT_FORMAT, "fingerprint": fp, "config": cfg.as_dict(), "iteration": iteration,
            "history": history, "best": best, "best_iteration": best_iteration}
    _save_checkpoint(path, {"params": params, "opt_state": opt_state, "best_params": best_params}, meta)
