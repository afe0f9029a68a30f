"""Gradient-based design: projected first-order steps in the unit box, with backtracking and checkpoints.

Each iteration evaluates the loss and its exact gradient over the whole batch of conditions at the
current design (one rollout per condition, differentiated through `lax.scan`), records it, and
proposes the next design with an optax step (normalized gradient descent with momentum, or Adam)
projected back onto the box. A step that raises the loss (or makes it non-finite) is rejected: the
design goes back to the last accepted point, the optimiser's state restarts there (its first step
is along −gradient, or −sign(gradient) for Adam: a descent direction) and the step size halves; an
accepted step lets it grow back. The answer is the best *feasible* design evaluated; if none was
feasible there is no answer, only the report of why.

Checkpoints are JSON, written atomically (`teleop_jax.io`: temporary file, fsync, rename) every `checkpoint_every`
iterations and at the end; a rerun with the same configuration continues from the last one.
"""

from __future__ import annotations

import hashlib
import json
import math
import time
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
import optax

from ..errors import UserError
from ..io.jsonfile import write_json
from .config import DesignConfig, config_to_dict
from .problem import DesignProblem

CHECKPOINT_VERSION = 1


def make_optimiser(method: str, learning_rate: float) -> optax.GradientTransformation:
    """'adam': Adam in the unit box (each coordinate moves at about the learning rate per step).
    'normalized-gd': gradient descent with momentum on the gradient scaled to unit norm, so the
    step keeps the gradient's direction across coordinates (the steepest parameters move most)."""
    if method == "adam":
        return optax.adam(learning_rate)
    if method == "normalized-gd":
        unit = optax.stateless(lambda g, _: jax.tree.map(lambda x: x / (jnp.linalg.norm(x) + 1e-12), g))
        return optax.chain(unit, optax.sgd(learning_rate, momentum=0.5))
    raise UserError(f"unknown optimiser method {method!r}; choose adam or normalized-gd")


def config_hash(config: DesignConfig) -> str:
    """Identity of a design run for resuming: everything but the iteration count and the baseline,
    so a finished run can be continued with more iterations."""
    table = config_to_dict(config)
    table.pop("baseline")
    table["optimiser"].pop("iterations")
    text = json.dumps(table, sort_keys=True, default=str)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _history_row(kind: str, iteration: int, summary: dict, rollouts: int, wall: float, accepted: bool, lr: float):
    return dict(kind=kind, iteration=iteration, loss=summary["loss"], objective=summary["objective"],
                feasible=summary["feasible"], diverged=summary["diverged"],
                passivity_margin=summary["passivity_margin"], decay_margin=summary["decay_margin"],
                rollouts=rollouts, wall_time=wall, accepted=accepted, step_scale=lr,
                params=summary["params"])


class GradientDesign:
    """Resumable projected-Adam design over a `DesignProblem`."""

    def __init__(self, problem: DesignProblem, checkpoint: str | Path | None = None,
                 progress: Callable[[str], None] | None = None):
        self.problem = problem
        self.config = problem.config
        self.checkpoint = Path(checkpoint) if checkpoint else None
        self.progress = progress or (lambda line: None)
        opt = self.config.optimiser
        self.tx = make_optimiser(opt.method, opt.learning_rate)
        self.state = None

    # state ----------------------------------------------------------------------
    def _fresh_state(self) -> dict:
        u0 = np.clip(self.problem.start(), 0.0, 1.0)
        return dict(version=CHECKPOINT_VERSION, config_hash=config_hash(self.config), iteration=0,
                    u=u0.tolist(), accepted_u=None, accepted_loss=None,
                    opt_state=self._flatten(self.tx.init(jnp.asarray(u0, jnp.float32))),
                    accepted_grad=None, step_scale=1.0, rollouts=0, wall_time=0.0,
                    history=[], best=None, done=False)

    @staticmethod
    def _flatten(opt_state) -> list:
        return [np.asarray(leaf).tolist() for leaf in jax.tree.leaves(opt_state)]

    def _unflatten(self, leaves: list):
        template = self.tx.init(jnp.zeros(self.problem.space.dim, jnp.float32))
        treedef = jax.tree.structure(template)
        dtypes = [np.asarray(x).dtype for x in jax.tree.leaves(template)]
        return jax.tree.unflatten(treedef, [jnp.asarray(np.asarray(v, d)) for v, d in zip(leaves, dtypes)])

    def load_or_init(self, fresh: bool = False) -> bool:
        """Load the checkpoint if there is one for this configuration; True when resuming."""
        if self.checkpoint and self.checkpoint.exists() and not fresh:
            try:
                state = json.loads(self.checkpoint.read_text())
            except json.JSONDecodeError as err:
                raise UserError(f"checkpoint {self.checkpoint} is unreadable ({err}); rerun with --fresh") from None
            if state.get("version") != CHECKPOINT_VERSION or state.get("config_hash") != config_hash(self.config):
                raise UserError(f"checkpoint {self.checkpoint} belongs to a different design configuration; "
                                "rerun with --fresh to start over")
            self.state = state
            return True
        self.state = self._fresh_state()
        return False

    def save(self) -> None:
        if self.checkpoint:
            # allow_nan: the checkpoint must give back exactly the floats it holds (inf included)
            write_json(self.checkpoint, self.state, allow_nan=True, indent=None, sort_keys=False)

    # the loop ---------------------------------------------------------------------
    def run(self, iterations: int | None = None, rollout_budget: int | None = None,
            stop_after: int | None = None) -> dict:
        """Iterate until `iterations` evaluations (default: the configuration's) or the rollout budget.

        `stop_after` stops this call after that many new evaluations (to test resuming).
        """
        if self.state is None:
            self.load_or_init()
        st = self.state
        total = self.config.optimiser.iterations if iterations is None else iterations
        every = self.config.optimiser.checkpoint_every
        done_now = 0
        opt_state = self._unflatten(st["opt_state"])
        while st["iteration"] < total and (rollout_budget is None or st["rollouts"] < rollout_budget):
            if stop_after is not None and done_now >= stop_after:
                break
            u = np.asarray(st["u"], np.float64)
            t0 = time.perf_counter()
            loss, grad, summary = self.problem.value_and_grad(u)
            st["wall_time"] += time.perf_counter() - t0
            st["rollouts"] += self.problem.n_conditions
            st["iteration"] += 1
            done_now += 1
            improved = math.isfinite(loss) and np.all(np.isfinite(grad)) and (
                st["accepted_loss"] is None or loss <= st["accepted_loss"])
            if summary["feasible"] and (st["best"] is None or summary["objective"] < st["best"]["objective"]):
                st["best"] = dict(u=u.tolist(), iteration=st["iteration"], rollouts=st["rollouts"],
                                  wall_time=st["wall_time"], **{k: summary[k] for k in (
                                      "loss", "objective", "params", "passivity_margin", "decay_margin",
                                      "steady_state_mismatch")})
            st["history"].append(_history_row(self.config.optimiser.method, st["iteration"], summary, st["rollouts"], st["wall_time"],
                                              bool(improved), st["step_scale"]))
            self.progress(
                f"iter {st['iteration']:4d}/{total}  loss {loss:11.5g}  J {summary['objective']:9.5g}  "
                f"{'feasible' if summary['feasible'] else 'infeasible'}  step x{st['step_scale']:.3g}  "
                f"rollouts {st['rollouts']}  {st['wall_time']:.1f}s"
                + ("" if improved else "  (rejected: back off)")
                + ("" if summary["feasible"] else "  [" + "; ".join(summary["infeasible_reasons"]) + "]"))
            if improved:
                st["accepted_u"], st["accepted_loss"] = u.tolist(), loss
                st["step_scale"] = min(1.0, st["step_scale"] * 1.5)
                base_u, base_grad = u, grad
            elif st["accepted_u"] is None:
                self.save()
                raise UserError(f"the start design gives a non-finite loss or gradient (loss {loss}); "
                                "check the configuration (bounds, delays, durations)")
            else:
                st["step_scale"] *= 0.5
                u = np.asarray(st["accepted_u"], np.float64)
                # The momentum direction need not descend: restart the optimiser, so that the next step is
                # along −gradient (normalized-gd) or −sign(gradient) (Adam): a descent direction.
                opt_state = self.tx.init(jnp.asarray(u, jnp.float32))
                base_u, base_grad = u, np.asarray(st["accepted_grad"], np.float64)
            if improved:
                st["accepted_grad"] = grad.tolist()
            updates, new_opt_state = self.tx.update(jnp.asarray(base_grad, jnp.float32), opt_state)
            new_u = np.clip(base_u + st["step_scale"] * np.asarray(updates, np.float64), 0.0, 1.0)
            opt_state = new_opt_state
            st["u"], st["opt_state"] = new_u.tolist(), self._flatten(opt_state)
            if st["iteration"] % every == 0:
                self.save()
        st["done"] = st["iteration"] >= total or (rollout_budget is not None and st["rollouts"] >= rollout_budget)
        self.save()
        return st
