"""Gradient-based design: projected first-order steps in the unit box, with a line search and checkpoints.

An iteration evaluates the loss and its exact gradient over the whole batch of conditions at the
current design (one rollout per condition, differentiated through `lax.scan`), and proposes a step
with an optax transformation (normalized gradient descent with momentum, or Adam), projected back
onto the box. The step's length is found by a line search on forward evaluations only, each about
a third of a gradient's cost: the step is halved until the loss falls (a step that raises the loss
or makes it non-finite never becomes the design), then doubled while it keeps falling. Where no
step along the proposal helps, the optimiser's state restarts (its first step is along −gradient,
or −sign(gradient) for Adam: a descent direction) and the search repeats once from the same
gradient; where that fails too, the design has converged. The next search starts at 1.5 × the
accepted step, up to `max_step_scale` × the learning rate. The answer is the best *feasible* design
evaluated (line-search trials included); if none was feasible there is no answer, only the report
of why.

Checkpoints are JSON, written atomically (`teleop_jax.io`: temporary file, fsync, rename) every
`checkpoint_every` iterations and at the end; a rerun with the same configuration continues from
the last one.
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
from ..io.files import read_text
from ..io.jsonfile import write_json
from .config import DesignConfig, config_to_dict
from .problem import DesignProblem
from .summary import objective_text

CHECKPOINT_VERSION = 2
HALVINGS = 6      # a line search gives up below 2^-6 of its first step
DOUBLINGS = 3     # ... and grows a step that pays off at most 2^3 times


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


def best_record(u, iteration: int, rollouts: int, wall: float, summary: dict) -> dict:
    """What a design run keeps of its best feasible evaluation (the gradient method's and the baseline's)."""
    return dict(u=np.asarray(u).tolist(), iteration=iteration, rollouts=rollouts, wall_time=wall,
                **{k: summary[k] for k in ("loss", "objective", "params", "passivity_margin", "decay_margin",
                                           "steady_state_mismatch")})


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
                    u=u0.tolist(), opt_state=self._flatten(self.tx.init(jnp.asarray(u0, jnp.float32))),
                    step_scale=1.0, rollouts=0, wall_time=0.0, history=[], best=None,
                    stop_reason=None, done=False)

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
                state = json.loads(read_text(self.checkpoint, "checkpoint"))
            except json.JSONDecodeError as err:
                raise UserError(f"checkpoint {self.checkpoint} is unreadable ({err}); rerun with --fresh") from None
            if state.get("version") != CHECKPOINT_VERSION or state.get("config_hash") != config_hash(self.config):
                raise UserError(f"checkpoint {self.checkpoint} belongs to a different design configuration "
                                "or an older teleop-jax; "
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
    def _evaluate(self, u, with_grad: bool, kind: str, step_scale: float, accepted: bool):
        """One evaluation at u: counted, recorded, the best feasible design kept, a progress line."""
        st = self.state
        t0 = time.perf_counter()
        if with_grad:
            loss, grad, summary = self.problem.value_and_grad(u)
        else:
            (loss, summary), grad = self.problem.value(u), None
        st["wall_time"] += time.perf_counter() - t0
        st["rollouts"] += self.problem.n_conditions
        if summary["feasible"] and (st["best"] is None or summary["objective"] < st["best"]["objective"]):
            st["best"] = best_record(u, st["iteration"], st["rollouts"], st["wall_time"], summary)
        st["history"].append(_history_row(kind, st["iteration"], summary, st["rollouts"], st["wall_time"],
                                          accepted, step_scale))
        self.progress(
            f"{'iter' if with_grad else '  line'} {st['iteration']:4d}  loss {loss:11.5g}  "
            f"J {objective_text(summary['objective'])}  "
            f"{'feasible' if summary['feasible'] else 'infeasible'}  step x{step_scale:.3g}  "
            f"rollouts {st['rollouts']}  {st['wall_time']:.1f}s"
            + ("" if summary["feasible"] else "  [" + "; ".join(summary["infeasible_reasons"]) + "]"))
        return loss, grad

    def _line_search(self, u, loss, updates, scale):
        """The step along `updates` (scaled by `scale`, halved / doubled) that lowers the loss most, on
        forward evaluations: (new u, its loss, the accepted scale), or None where no step lowers it."""
        trial = lambda c: np.clip(u + c * updates, 0.0, 1.0)     # (optax's updates carry the learning rate)
        for _ in range(HALVINGS + 1):
            value, _ = self._evaluate(trial(scale), False, "line search", scale, False)
            if math.isfinite(value) and value < loss:
                break
            scale *= 0.5
        else:
            return None
        history = self.state["history"]
        best = (trial(scale), value, scale, len(history) - 1)
        for _ in range(DOUBLINGS):
            if 2 * scale > self.config.optimiser.max_step_scale:
                break
            value, _ = self._evaluate(trial(2 * scale), False, "line search", 2 * scale, False)
            if not (math.isfinite(value) and value < best[1]):
                break
            scale *= 2
            best = (trial(scale), value, scale, len(history) - 1)
        history[best[3]]["accepted"] = True
        return best[:3]

    def run(self, iterations: int | None = None, rollout_budget: int | None = None,
            stop_after: int | None = None) -> dict:
        """Iterate until `iterations` gradient evaluations (default: the configuration's), the
        rollout budget, or convergence.

        `stop_after` stops this call after that many new iterations (to test resuming).
        """
        if self.state is None:
            self.load_or_init()
        st = self.state
        opt = self.config.optimiser
        total = opt.iterations if iterations is None else iterations
        done_now = 0
        opt_state = self._unflatten(st["opt_state"])
        while (st["iteration"] < total and st["stop_reason"] is None
               and (rollout_budget is None or st["rollouts"] < rollout_budget)):
            if stop_after is not None and done_now >= stop_after:
                break
            u = np.asarray(st["u"], np.float64)
            st["iteration"] += 1
            done_now += 1
            loss, grad = self._evaluate(u, True, opt.method, st["step_scale"], True)
            if not (math.isfinite(loss) and np.all(np.isfinite(grad))):
                if st["iteration"] == 1:
                    self.save()
                    raise UserError(f"the start design gives a non-finite loss or gradient (loss {loss}); "
                                    "check the configuration (bounds, delays, durations)")
                # (a line search accepted this design on a finite loss: its gradient overflowed)
                st["stop_reason"] = f"non-finite gradient at iteration {st['iteration']}"
                self.progress(st["stop_reason"] + ": stopping; the best design so far stands")
                break
            found = None
            for restart in (False, True):
                if restart:
                    # The momentum direction need not descend: restart the optimiser, so that the step
                    # is along −gradient (normalized-gd) or −sign(gradient) (Adam), a descent direction.
                    opt_state = self.tx.init(jnp.asarray(u, jnp.float32))
                updates, new_state = self.tx.update(jnp.asarray(grad, jnp.float32), opt_state)
                found = self._line_search(u, loss, np.asarray(updates, np.float64), st["step_scale"])
                if found is not None:
                    opt_state = new_state
                    break
            if found is None:           # no step along −gradient lowers the loss either
                st["stop_reason"] = f"converged at iteration {st['iteration']}"
                self.progress(st["stop_reason"] + ": no step along the gradient lowers the loss")
            else:
                new_u, _, scale = found
                st["u"], st["step_scale"] = new_u.tolist(), min(opt.max_step_scale, 1.5 * scale)
            st["opt_state"] = self._flatten(opt_state)
            if st["iteration"] % opt.checkpoint_every == 0:
                self.save()
        st["done"] = (st["iteration"] >= total or st["stop_reason"] is not None
                      or (rollout_budget is not None and st["rollouts"] >= rollout_budget))
        self.save()
        return st
