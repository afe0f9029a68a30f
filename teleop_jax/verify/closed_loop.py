"""A trained channel inside the simulator: closed-loop rollouts, integral passivity, tracking.

`run(channels, notes, conditions, force, params, setup)` evaluates the channels of a run (the
learned one, with and without the passivity controller) beside the modified wave channel (with
and without it) through the one evaluation layer (`teleop_jax.evaluate`: same inputs, same draws,
one summary), and picks the worst learned rollout per condition for a figure.

`default_conditions(data_config, ...)` are the scenarios that tell channels apart: the training
disturbance (in free space and in contact with K_e = 0.19 N/m, which the paper's gains keep
stable), the ideal network, twice the delay, ten times the noise, an operator impedance, contact
with that impedance, and stiff contact with the loop's gains from `teleop-jax design`.
"""

from __future__ import annotations

import math
import time

import numpy as np

# the scenario layer (`teleop_jax.conditions`), also found here beside the closed loop it feeds
from teleop_jax.conditions import (CONTACT_STIFFNESS, CONTACT_SUFFIX, DRAW_SEED, FORCE_SEED, OPERATOR,  # noqa: F401
                                   STIFF_CONTACT, default_conditions, error_source_conditions,  # noqa: F401
                                   held_out_forces, held_out_rollouts)  # noqa: F401
from teleop_jax.errors import UserError
from teleop_jax.evaluate import Setup, evaluate, public, records_of, summarise, tally_of, worst_rollout
from teleop_jax.sim import DelayLineChannel, modified_wave
from teleop_jax.sim.passivity import PC_SUFFIX
from teleop_jax.sim.observer import PASS_TIME, in_the_loop
from teleop_jax.verify import leaderboard

CONTACT_SIGNALS = ("x_m", "x_s", "F_h", "F_e", "E")   # what `contact_row` reads


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


def contact_row(records: dict, status) -> dict:
    """Tracking and travel in one contact condition (`benchmarks/contact_tradeoff.py`): verify's
    tracking RMS of x_m − x_s and F_h − F_e and share diverged (`evaluate.summarise` of the records'
    tally), and, pooled the same way over the healthy rollouts, the RMS of x_m, x_s, F_h and F_e and
    the alignment of F_e with F_h, <F_h, F_e> / (|F_h| |F_e|)."""
    summary = summarise(tally_of(records), status)
    healthy = summary["_status"] < 0
    r = {k: np.asarray(records[k], np.float64)[healthy] for k in ("x_m", "x_s", "F_h", "F_e")}
    return {**{k: summary[k] for k in ("position_rms_m", "force_rms_N")},
            "x_m_rms_m": _rms(r["x_m"]), "x_s_rms_m": _rms(r["x_s"]), "F_h_rms_N": _rms(r["F_h"]),
            "F_e_rms_N": _rms(r["F_e"]),
            "alignment": float(np.mean(r["F_h"] * r["F_e"]) / (_rms(r["F_h"]) * _rms(r["F_e"]))),
            "share_diverged": summary["share_diverged"]}


def slave_travel_needed(row: dict, force_target: float, stiffness: float) -> float:
    """The least RMS of x_s [m] with which a channel of `row`'s F_h and alignment c
    (`contact_row`) reaches force tracking RMS `force_target` T, where F_e = K_e·x_s (a wall
    without damping): |F_h − F_e|² = |F_h|² − 2c|F_h||F_e| + |F_e|² ≤ T² needs
    |F_e| ≥ c|F_h| − √(c²|F_h|² − |F_h|² + T²). inf where no |F_e| reaches T at that alignment."""
    h, c = row["F_h_rms_N"], row["alignment"]
    disc = (c * h) ** 2 - (h ** 2 - force_target ** 2)
    return float((c * h - math.sqrt(disc)) / stiffness) if disc >= 0 and c > 0 else math.inf


OBSERVED = "observed-learned"   # verify --observer: the learned channel behind the held-noise observer
PASS_TIMES = (0.0, 0.01, 0.02, 0.05, 0.1)   # s: the pass times `select_pass_time` tries
SELECTION_SEED = 1              # offset of the rollouts a pass time is chosen on (verify reports on seed 0)
SELECTION_ROLLOUTS = 64         # at most, per pass time


def compared_channels(learned, label: str = "learned", observer_sample_time: float | None = None,
                      observer_pass_time: float = PASS_TIME) -> dict:
    """The learned channel and the modified wave channel, each with and without the controller;
    with `observer_sample_time` (the noise's, in s) also the learned channel behind the held-noise
    observer (`sim.observer`, passing its noise high-passed at `observer_pass_time` s) and
    `observed-wave` at that same pass time, each ± controller: the two then differ by the learned
    part alone (the pass time moves the tracking more than the learned residual does: inside the
    controller at 1 024 × 60 s, observed-wave tracks at 0.298 m with τ = 0.1 s, the registry's,
    and 0.259 m with 0.02 s; `docs/channels.md`)."""
    def both(name, channel, pass_time=None) -> dict:
        """`channel` placed by `sim.observer.in_the_loop`, without and with the controller."""
        return {name + suffix: in_the_loop(channel, pass_time=pass_time, sample_time=observer_sample_time,
                                           controller=controller)
                for suffix, controller in (("", False), (PC_SUFFIX, True))}

    wave = DelayLineChannel(modified_wave)
    channels = both(label, learned) | both("modified-wave", wave)
    if observer_sample_time is not None:
        channels |= both(OBSERVED, learned, observer_pass_time) | both("observed-wave", wave, observer_pass_time)
    return channels


def select_pass_time(channel, data_config, params, *, taus=PASS_TIMES, rollouts: int = SELECTION_ROLLOUTS,
                     duration: float = 60.0,
                     seed: int = SELECTION_SEED, progress=None) -> dict:
    """The observer's pass time for `channel`, chosen on rollouts it is not then reported on: of
    `channel` behind the observer inside the passivity controller (the deployment the closed-loop
    target is about), under the training disturbance on the held-out rollouts of `seed`, the τ of
    `taus` whose *worst* rollout tracks best (`_by_worst_rollout`).

    Why the worst and not the pooled RMS: a small τ withholds more noise, so the bare channel
    loses energy more often and the controller must act; where it acts often it decouples the
    loop in a few rollouts (tens of metres), and at scale those rollouts dominate the pooled
    figure. Measured on the Table 4 run: τ = 0 had the lowest pooled RMS on 64 rollouts of seed 1
    (0.291 m, worst 1.1 m) and 1.20 m pooled on 1 024 of seed 0 (worst 35 m). Returns
    ``{"pass_time", "seed", "rollouts", "duration_s", "rows"}`` with one row per τ."""
    taus = sorted({float(t) for t in taus})
    if not taus or any(not t >= 0 for t in taus):
        raise UserError(f"pass times must be >= 0 s, got {taus}")
    candidates = {t: in_the_loop(channel, pass_time=t, sample_time=data_config.noise_sample_time) for t in taus}
    best, rows = _by_worst_rollout(candidates, "pass_time", data_config, params, rollouts, duration, seed, progress)
    return {"pass_time": best, "seed": int(seed), "rollouts": rollouts, "duration_s": duration, "rows": rows}


def _by_worst_rollout(candidates: dict, key: str, data_config, params, rollouts, duration, seed, progress):
    """(the key of the best, one row per candidate with its key under `key`): each candidate
    channel (placed by `in_the_loop`: inside the controller) under the training disturbance on the
    held-out rollouts of `seed`; best = fewest diverged, then the lowest worst-rollout RMS, then the
    lowest pooled."""
    setup, force = held_out_rollouts(data_config, rollouts, duration, seed)
    conditions = default_conditions(data_config, quick=True)[0][:1]          # the training disturbance
    channels = {f"{key}={k}": c for k, c in candidates.items()}
    rows = [dict(public(r), **{key: k}) for k, r in zip(candidates, evaluate(channels, conditions, force, params,
                                                                              setup, progress=progress))]
    finite = lambda x: x if np.isfinite(x) else np.inf
    best = min(rows, key=lambda r: (r["share_diverged"], finite(r["position_rms_worst_m"]),
                                    finite(r["position_rms_m"])))
    return best[key], rows


def run(channels: dict, conditions, force, params, setup: Setup, *, learned: str | None = "learned",
        progress=None) -> dict:
    """Closed-loop rows of every channel under every condition, the controller's effect, and the
    records of the worst `learned` rollout per condition (all channels on its drive; None: none)."""
    start = time.perf_counter()
    rows = evaluate(channels, conditions, force, params, setup, progress=progress)
    by = {(r["channel"], j % len(conditions)): r for j, r in enumerate(rows)}   # channel-major, as evaluated
    effect = []
    for i, c in enumerate(conditions):
        for name in channels:
            if name.endswith(PC_SUFFIX) or (name + PC_SUFFIX) not in channels:
                continue
            a, b = by[(name, i)], by[(name + PC_SUFFIX, i)]
            effect.append(dict(condition=c.name or c.describe(), channel=name,
                               share_passive_gain=b["share_passive"] - a["share_passive"],
                               min_energy_gain=b["min_energy_J"] - a["min_energy_J"],
                               share_diverged_change=b["share_diverged"] - a["share_diverged"],
                               position_rms_cost=b["position_rms_m"] - a["position_rms_m"],
                               force_rms_cost=b["force_rms_N"] - a["force_rms_N"]))
    worst = []
    for i, c in enumerate(conditions if learned is not None else ()):
        index = worst_rollout(by[(learned, i)])
        recs = records_of(channels, c, force, params, setup, [index])
        worst.append(dict(condition=c, index=index, min_energy=float(by[(learned, i)]["_min_energy"][index]),
                          status=int(by[(learned, i)]["_status"][index]),
                          records={k: ({n: (v if n == "t" else v[0]) for n, v in r.items()}, int(s[0]))
                                   for k, (r, s) in recs.items()}))
    label = lambda j: conditions[j % len(conditions)].name or conditions[j % len(conditions)].describe()
    board = leaderboard.entries(rows, [c.name or c.describe() for c in conditions])
    return {"rows": [dict(public(r), condition=label(j)) for j, r in enumerate(rows)], "pc_effect": effect,
            "worst": worst, "leaderboard": board, "seconds": time.perf_counter() - start}


def markdown(cl: dict, figure_names: dict | None = None) -> list[str]:
    """The closed-loop section of a verify report (`figure_names` renames the figures it links)."""
    f = lambda v, spec=".4g": "–" if v is None or (isinstance(v, float) and not np.isfinite(v)) else format(v, spec)
    notes = cl.get("notes", {})
    lines = ["## Closed loop: the trained channel as the simulator's channel", "",
             f"Held-out operator inputs (force seed {cl['force_seed']}, never trained on), the same inputs and "
             "draws for every channel. Definitions (`teleop_jax/evaluate.py`): tracking RMS pooled over every step of "
             "every healthy rollout; *passive*: min over t of E(t) = ∫(M1·N1 − M2·N2)dt never below −10⁻⁶·max(1 J, "
             "max|E|) (float rounding) and not diverged. `+pc`: inside the two-port passivity controller.", ""]
    for name, note in notes.items():
        lines.append(f"* **{name}**: {note}")
    if cl.get("leaderboard"):
        lines += [""] + leaderboard.markdown(cl["leaderboard"])

    def candidate_row(label, r, chosen):
        """One candidate of a selection (`_by_worst_rollout`'s rows) as a table row."""
        return (f"| {label}{' (chosen)' if chosen else ''} | {f(r['position_rms_m'])} / "
                f"{f(r['position_rms_worst_m'])} | {100 * r['share_passive']:.1f} % | "
                f"{100 * r['share_diverged']:.1f} % |")

    selection = cl.get("pass_time_selection")
    if selection:
        lines += ["", f"The observer's pass time for the run's channel, chosen on {selection['rollouts']} rollouts × "
                      f"{selection['duration_s']:g} s of seed {selection['seed']} under the training disturbance, "
                      "inside the controller, by its worst rollout (`select_pass_time`):", "",
                  "| pass time τ [s] | position RMS [m] (pooled / worst rollout) | passive | diverged |",
                  "|---|---|---|---|"]
        lines += [candidate_row(f"{r['pass_time']:g}", r, r["pass_time"] == selection["pass_time"])
                  for r in selection["rows"]]
    lines += ["", "*min E*: the lowest channel energy E(t) of a rollout, E(0) = 0 included (so <= 0: 0 when the "
              "channel never gave back more energy than it had absorbed; `teleop_jax/evaluate.py`).",
              "", "| condition | rollouts × s | channel | passive | min E [J] (worst / median) | diverged | "
              "position RMS [m] (pooled / worst) | force RMS [N] (pooled / worst) |", "|---|---|---|---|---|---|---|---|"]
    for r in cl["rows"]:
        tag = " (" + notes[r["channel"].removesuffix("+pc")].split(":")[0] + ")" if r["channel"].removesuffix(
            "+pc") in notes else ""
        lines.append(f"| {r['condition']} | {r['n']} × {f(r['duration_s'], 'g')} | {r['channel']}{tag} | "
                     f"{100 * r['share_passive']:.1f} % | {f(r['min_energy_J'], '.3g')} / "
                     f"{f(r['median_min_energy_J'], '.3g')} | {100 * r['share_diverged']:.1f} % | "
                     f"{f(r['position_rms_m'])} / {f(r['position_rms_worst_m'])} | "
                     f"{f(r['force_rms_N'])} / {f(r['force_rms_worst_N'])} |")
    lines += ["", "What the passivity controller buys and costs (with − without):", "",
              "| condition | channel | Δ share passive | Δ min E [J] | Δ diverged | Δ position RMS [m] | Δ force RMS [N] |",
              "|---|---|---|---|---|---|---|"]
    for e in cl["pc_effect"]:
        lines.append(f"| {e['condition']} | {e['channel']} | {100 * e['share_passive_gain']:+.1f} pp | "
                     f"{f(e['min_energy_gain'], '+.3g')} | {100 * e['share_diverged_change']:+.1f} pp | "
                     f"{f(e['position_rms_cost'], '+.3g')} | {f(e['force_rms_cost'], '+.3g')} |")
    if cl.get("free_space_note"):
        lines += ["", cl["free_space_note"]]
    for name in cl.get("plots", []):
        name = (figure_names or {}).get(name, name)
        lines += ["", f"![{name}]({name})"]
    return lines
