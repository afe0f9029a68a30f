"""Fine-tuning's comparison and report (`teleop-jax finetune`): the offline and the fine-tuned
channel beside the modified wave channel on verify's held-out rollouts, and finetune.md."""

from __future__ import annotations

import dataclasses
import math
import time

import jax
import jax.numpy as jnp
import numpy as np

from ..conditions import CONTACT_STIFFNESS, FORCE_SEED, OPERATOR, default_conditions, held_out_rollouts
from ..evaluate import Condition, build_drive, public, summarise, tally_of
from .finetune import TARGET_TEXT, LossWeights, draw_batch, sim_config, simulate_records, terms_of


def compare(channels: dict, data_config, plant, rollouts: int, duration: float, *, progress=None) -> dict:
    """Every channel (label → channel) on the same held-out rollouts: those of
    ``verify --rollouts ROLLOUTS --duration DURATION`` (its held-out forces, and its draws through
    `evaluate.build_drive`: the same in every condition), under the training disturbance in free
    space, in contact and with verify's operator impedance (where force tracking depends on the
    channel), summarised by `evaluate.summarise` (tracking RMS, share passive, ...), with each
    channel's loss terms against the ideal response on those very rollouts, and the ideal response
    itself (the modified wave channel on the ideal network) for reference. One simulation per
    channel (the three conditions in one batch, recorded)."""
    say = progress or (lambda message: None)
    c = data_config
    setup, force = held_out_rollouts(c, rollouts, duration)
    config = sim_config(c, setup.n_steps)
    free, contact = default_conditions(c, quick=True)[0]              # the training disturbance
    conditions = [free, contact, dataclasses.replace(free, **OPERATOR, name="training disturbance, operator impedance")]
    names = tuple(x.name for x in conditions)
    ideal = [Condition(delay=c.delay)] * len(conditions)
    drives = (build_drive(force, conditions, setup), build_drive(force, ideal, setup))
    part_of = np.repeat(np.arange(len(conditions)), rollouts)          # condition-major, as build_drive
    batch = draw_batch(c, plant.replace(**free.plant()), jnp.tile(force, (len(conditions), 1)), part_of == 1, None,
                       config, drives, operator=part_of == 2)         # verify's plants, per condition
    rows = []

    def add(label, records, status, versus, names=names):
        for k, name in enumerate(names):
            pick = lambda a: np.asarray(a)[part_of == k]
            r = {key: pick(v) for key, v in records.items()}
            row = dict(name=name, channel=label, **public(summarise(tally_of(r), pick(status))))
            if versus:
                terms = terms_of(r, jnp.asarray(pick(status)), {key: pick(v) for key, v in batch.ideal.items()},
                                 LossWeights())
                row["versus_ideal"] = {key: float(terms[key]) for key in ("position", "force", "passivity")}
            rows.append(row)

    for label, channel in channels.items():
        start = time.perf_counter()
        records, status = simulate_records(channel, batch, config)
        jax.block_until_ready(status)
        say(f"{label}: {len(part_of)} held-out rollouts × {duration:g} s (free space, contact, operator impedance), "
            f"{time.perf_counter() - start:.1f} s")
        add(label, records, status, True)
    ideal_rows = len(rows)
    add("modified-wave", batch.ideal, np.full(len(part_of), -1, np.int32), False,
        tuple(n.replace("training disturbance", "ideal network (constant T0, no noise)") for n in names))
    return {"rollouts": rollouts, "duration_s": duration, "force_seed": int(c.seed) + FORCE_SEED,
            "draw_seed": setup.seed, "rows": rows[:ideal_rows], "ideal_network": rows[ideal_rows:]}


def _f(value, spec: str = ".4g") -> str:
    return "–" if value is None or (isinstance(value, float) and not math.isfinite(value)) else format(value, spec)


def markdown(report: dict) -> str:
    """finetune.md: what was tuned, the held-out selection before / after, the closed-loop
    comparison on the same held-out rollouts, the offline test metrics before / after."""
    f = _f
    cfg, result, cmp_ = report["config"], report["result"], report["comparison"]
    before, after = result["before"], result["after"]
    resumed = result.get("resumed_from")
    moved = "; ".join(f"{side} ({s['combination']}): {', '.join(s['in_reach_of_gradients']) or 'nothing'}"
                      for side, s in report["trainable"].items())
    lines = [f"# Closed-loop fine-tuning of `{report['source']}`", "", f"`{report['command']}`", "",
             f"{result['iterations']} iterations of {cfg['batch']} rollouts × {cfg['horizon']:g} s under the training "
             f"disturbance ({report['disturbance']}), {100 * cfg['contact_share']:.0f} % in contact "
             f"(K_e = {CONTACT_STIFFNESS} N/m)"
             + (f", {100 * cfg['operator_share']:.0f} % with the operator impedance (B_h = "
                f"{OPERATOR['operator_damping']:g} N·s/m, K_h = {OPERATOR['operator_stiffness']:g} N/m)"
                if cfg.get("operator_share") else "")
             + f"; Adam, learning rate {cfg['learning_rate']:g} (residual gains {cfg['gain_learning_rate']:g}), "
             f"gradient norm clipped at {cfg['clip_norm']:g}; loss = "
             f"{cfg['position_weight']:g}·position + {cfg['force_weight']:g}·force + "
             f"{cfg['passivity_weight']:g}·passivity; {result['seconds']:.0f} s"
             + (f" (resumed after iteration {resumed})" if resumed is not None else "") + ".", "",
             TARGET_TEXT[cfg.get("target", "ideal")] + " *Passivity* is the time-mean of the negative channel "
             "energy relative to the ideal's energy scale (`teleop_jax/learned/finetune.py`).", "",
             f"What moved: {moved}. The standardisation constants, trees, Prophet and the combination stay as fitted.",
             ""]
    kept = result["history"][result["best_iteration"]].get("residual_gain")
    if kept:
        lines += ["Residual gain of the kept iterate (1 as fitted, 0 is the exact wave law): "
                  + ", ".join(f"{side} {g:.3f}" for side, g in kept.items()) + ".", ""]
    if cfg.get("observer_pass_time") is not None:
        lines += [f"Behind the held-noise observer, pass time {cfg['observer_pass_time']:g} s (`sim.observer`): the "
                  "training batches, the selection set and the comparison's *offline* and *fine-tuned* rows all run "
                  "the channel behind it; *observed-wave* is the modified wave law behind it at its registered "
                  "settings.", ""]
    if cfg.get("inside_controller"):
        lines += ["Inside the two-port passivity controller (`--inside-controller`): the training batches and the "
                  "selection set run the channel inside it, so the comparison's *fine-tuned+pc* row is the "
                  "deployment that was tuned.", ""]
    lines += [f"## Held-out selection set ({cfg['eval_rollouts']} rollouts × {report['eval_seconds']:g} s, own seeds)",
              "", "| | loss | position | force | passivity | diverged |", "|---|---|---|---|---|---|"]
    rows = [("offline fit (iteration 0)", before), (f"kept: iteration {result['best_iteration']}", after)]
    if result.get("modified_wave"):
        rows.append(("modified wave channel (reference)", result["modified_wave"]))
    for label, t in rows:
        lines.append(f"| {label} | {f(t['loss'])} | {f(t['position'])} | {f(t['force'])} | {f(t['passivity'])} | "
                     f"{100 * t['diverged']:.0f} % |")
    if result["best_iteration"] > 0:
        verdict = f"Fine-tuning lowered the held-out loss by {100 * (1 - after['loss'] / before['loss']):.1f} %."
    else:
        verdict = "No iterate beat the offline fit on the held-out set: the run keeps the offline parameters."
    lines += ["", verdict, "", "![loss and held-out score per iteration](finetune.png)", "",
              f"## Closed loop on the same held-out rollouts ({cmp_['rollouts']} × {cmp_['duration_s']:g} s per "
              f"condition; verify's forces, seed {cmp_['force_seed']}, and draws, seed {cmp_['draw_seed']})", "",
              "Tracking RMS pooled over every healthy step (position x_m − x_s, force F_h − F_e; *passive*: min E, "
              "the lowest E(t) with E(0) = 0 included, never below float rounding; `teleop_jax/evaluate.py`). "
              "*vs ideal*: the loss's terms on these rollouts. "
              "`+pc`: inside the two-port passivity controller.", "",
              "| condition | channel | passive | min E [J] | diverged | position RMS [m] | force RMS [N] | "
              "vs ideal: position | vs ideal: force |", "|---|---|---|---|---|---|---|---|---|"]
    for r in cmp_["rows"] + cmp_["ideal_network"]:
        v = r.get("versus_ideal", {})
        lines.append(f"| {r['name']} | {r['channel']} | {100 * r['share_passive']:.1f} % | "
                     f"{f(r['min_energy_J'], '.3g')} | {100 * r['share_diverged']:.1f} % | {f(r['position_rms_m'])} | "
                     f"{f(r['force_rms_N'])} | {f(v.get('position'))} | {f(v.get('force'))} |")
    by = {(r["name"], r["channel"]): r for r in cmp_["rows"]}
    lines.append("")
    for name in dict.fromkeys(r["name"] for r in cmp_["rows"]):
        o, t, w = (by.get((name, c)) for c in ("offline", "fine-tuned", "modified-wave"))
        if o and t and w:
            lines.append(f"* {name}: position RMS {f(o['position_rms_m'])} → {f(t['position_rms_m'])} m (modified "
                         f"wave {f(w['position_rms_m'])} m); force RMS {f(o['force_rms_N'])} → "
                         f"{f(t['force_rms_N'])} N (modified wave {f(w['force_rms_N'])} N); vs ideal "
                         f"{f(o['versus_ideal']['position'])} → {f(t['versus_ideal']['position'])} (modified wave "
                         f"{f(w['versus_ideal']['position'])}); "
                         f"passive {100 * o['share_passive']:.1f} → {100 * t['share_passive']:.1f} % without the "
                         "controller.")
    r2 = lambda m, o: m["stack"]["standardised"][o]["r2"]
    rmse = lambda m, o: m["stack"]["standardised"][o]["rmse"]
    lines += ["", "## Offline test metrics (the stack, standardised; open-loop data of the dataset's channel)", "",
              "| | R² N1 | R² M2 | RMSE N1 | RMSE M2 |", "|---|---|---|---|---|"]
    for label, m in (("offline fit", report["offline_metrics"]["before"]),
                     ("fine-tuned", report["offline_metrics"]["after"])):
        lines.append(f"| {label} | {r2(m, 'N1'):.5f} | {r2(m, 'M2'):.5f} | {rmse(m, 'N1'):.4g} | {rmse(m, 'M2'):.4g} |")
    return "\n".join(lines) + "\n"
