"""The closed-loop part of `verify` that both recipes share: the sizes, the observer setting, the
channels compared (the run's, the modified wave channel, the observer's, the deployment's), the
rollouts, the figures and the leaderboard."""

from __future__ import annotations

import math
from pathlib import Path

from ..errors import UserError
from ..io.toml import read_package_toml


def observer_setting(observer: bool, pass_time) -> bool | float | str:
    """False (no observer), the learned channel's pass time behind it in s, or "auto"."""
    from ..sim.observer import PASS_TIME

    if not observer:
        return False
    if pass_time is None or pass_time == "auto":
        return PASS_TIME if pass_time is None else pass_time
    try:
        value = float(pass_time)
    except (TypeError, ValueError):
        value = math.nan
    if not value >= 0:
        raise UserError(f"the observer's pass time is a number of seconds >= 0 or 'auto', got {pass_time!r}")
    return value


def deployed_rivals(deployed, noise_sample_time: float, observer_on: bool, observer_pass_time) -> dict:
    """The deployment and what it must beat beyond the modified wave channel: `observed-wave` at the
    deployment's pass time, inside the controller (and bare, unless the verify's observer rows
    already hold it at that pass time)."""
    from ..sim.passivity import PC_SUFFIX
    from ..sim import DelayLineChannel, modified_wave
    from ..sim.observer import in_the_loop

    record = deployed.record
    out = {"deployed": deployed}
    if record["pass_time"] is not None and not (observer_on and observer_pass_time == record["pass_time"]):
        label = f"observed-wave@{record['pass_time']:g}s"
        out |= {label + suffix: in_the_loop(DelayLineChannel(modified_wave), pass_time=record["pass_time"],
                                            sample_time=noise_sample_time, controller=controller)
                for suffix, controller in (("", False), (PC_SUFFIX, True))}
    return out


def run_closed_loop(cfg, learned, sizes: dict, quick: bool, seed: int, say, out: Path, observer=False,
                    deployed=None, networks=None) -> dict:
    """The run's channel beside the modified wave channel, each with and without the controller,
    under the default conditions on held-out inputs: the main conditions at ``sizes["main"]``
    (rollouts, seconds), the others at ``sizes["extra"]``; the worst learned rollouts plotted (with a
    deployment, the deployment's; the bare fit then runs the main conditions at the extra size too).
    With `observer` (False, the learned channel's pass time in s, or "auto": `select_pass_time`
    on the main size's rollouts of seed `seed` + 1, at most 64), also the run's channel behind the
    held-noise observer, and `observed-wave`. `deployed`: the run's deployment (`teleop_jax.deploy`),
    its rows beside the rest. `networks`: the packet networks of the packet-loss conditions (None: the default)."""
    from ..sim.passivity import PC_SUFFIX
    from ..learned.load import NOT_CAUSAL
    from ..plotting.closed_loop import plot_rollout_per_channel, plot_tracking
    from ..plotting.leaderboard import plot_leaderboard
    from ..sim import params_from_dict
    from ..sim.observer import PASS_TIME
    from ..verify import closed_loop, leaderboard

    groups = dict(zip(("main", "extra"), closed_loop.default_conditions(cfg, quick, networks)))
    params = params_from_dict(dict(cfg.params))
    selection = None
    if observer == "auto":
        # chosen on the main size's rollouts (at most 64) of another seed than the report's
        chooser = dict(rollouts=min(sizes["main"][0], closed_loop.SELECTION_ROLLOUTS), duration=sizes["main"][1],
                       seed=seed + closed_loop.SELECTION_SEED, progress=say)
        say(f"observer: its pass time for the run's channel, on {chooser['rollouts']} rollouts × "
            f"{chooser['duration']:g} s of seed {chooser['seed']}")
        selection = closed_loop.select_pass_time(learned, cfg, params, **chooser)
        observer = selection["pass_time"]
    on = observer is not False
    channels = closed_loop.compared_channels(learned, observer_sample_time=cfg.noise_sample_time if on else None,
                                             observer_pass_time=observer if on else PASS_TIME)
    if deployed is not None:
        # the run's deployment beside the best analytic channel: the same law behind the same observer;
        # the bare fit stays (its passivity is evidence), the fit inside the controller is the deployment's job
        channels.pop("learned" + PC_SUFFIX, None)
        channels |= deployed_rivals(deployed, cfg.noise_sample_time, on, observer)
    force_seed = int(cfg.seed) + closed_loop.FORCE_SEED + int(seed)
    notes = {} if learned.causal else {"learned": NOT_CAUSAL}
    if on:
        obs = channels[closed_loop.OBSERVED]
        tried = ", ".join(format(r["pass_time"], "g") for r in selection["rows"]) if selection else ""
        chosen = "" if selection is None else (
            f" (chosen among {tried} s on {selection['rollouts']} rollouts × {selection['duration_s']:g} s of seed "
            f"{selection['seed']}, inside the controller, by its worst rollout)")
        notes[closed_loop.OBSERVED] = (f"behind the held-noise observer: the run's channel on each port's clean estimate "
                                       f"plus its noise high-passed at {obs.pass_time:g} s{chosen}, with a "
                                       f"{obs.charge:g} J energy reserve per port (docs/channels.md); `observed-wave` "
                                       f"is the modified wave law behind it, at the same pass time")
    # With a deployment, what runs is the deployment: the bare fit is evidence beside it and runs every
    # condition at the extra size, the main ones included (at 1 024 x 60 s it was the costliest channel
    # of all: 644 of the 1 441 s of a paper run's closed loop, the deployment 411 s). Worst rollouts:
    # the deployment's.
    apart = ("learned",) if deployed is not None and sizes["main"] != sizes["extra"] and groups["main"] else ()
    shown = "learned" if deployed is None else "deployed"
    if deployed is not None:
        from ..deploy import describe

        notes["deployed"] = f"the run's deployment: {describe(deployed.record)} (deploy.md)"
    if apart:
        notes["learned"] = (f"the bare fit, at {sizes['extra'][0]} × {sizes['extra'][1]:g} s in every condition: "
                            "evidence beside the deployment, which is what runs at the main size")
    loop = {"rows": [], "pc_effect": [], "force_seed": force_seed, "sizes": {}, "notes": notes, "plots": [],
            "seconds": 0.0, "pass_time_selection": selection, "leaderboard": []}

    def add(part, duration, only=None):
        """`closed_loop.run`'s rows and leaderboard entries (of the channels `only`, if given)."""
        keep = lambda r: only is None or r["channel"] in only        # noqa: E731
        for r in part["rows"]:
            r["duration_s"] = duration
        loop["rows"] += [r for r in part["rows"] if keep(r)]
        loop["pc_effect"] += [e for e in part["pc_effect"] if keep(e)]
        loop["leaderboard"] += [e for e in part["leaderboard"] if keep(e)]
        loop["seconds"] += part["seconds"]

    for group, conditions in groups.items():
        if not conditions:
            continue
        n_rollouts, duration = sizes[group]
        setup, force = closed_loop.held_out_rollouts(cfg, n_rollouts, duration, seed)
        here = {k: c for k, c in channels.items() if not (group == "main" and k in apart)}
        part = closed_loop.run(here, conditions, force, params, setup, learned=shown, progress=say)
        add(part, duration)
        loop["sizes"][group] = {"rollouts": n_rollouts, "duration_s": duration}
        if group == "main" and apart:
            small, small_force = closed_loop.held_out_rollouts(cfg, *sizes["extra"], seed)
            bare = {k: channels[k] for k in (*apart, leaderboard.REFERENCE)}
            add(closed_loop.run(bare, conditions, small_force, params, small, learned=None, progress=say),
                sizes["extra"][1], only=apart)
        for w in part["worst"]:
            name = f"verify_worst_rollout_{len(loop['plots'])}.png"
            plot_rollout_per_channel(w, out / name, title=f"worst {shown} rollout (#{w['index']} of {n_rollouts}) "
                                                          f"under {w['condition'].describe()}: every channel on "
                                                          "its inputs and draws")
            loop["plots"].append(name)
    plot_tracking(loop["rows"], out / "verify_tracking.png",
                  title="closed-loop tracking on held-out inputs (" + "; ".join(
                      f"{k}: {v['rollouts']} rollouts × {v['duration_s']:g} s" for k, v in loop["sizes"].items()) + ")")
    loop["plots"].append("verify_tracking.png")
    if loop["leaderboard"]:
        plot_leaderboard(loop["leaderboard"], out / "verify_leaderboard.png",
                         title="every channel against the modified wave channel on the same held-out rollouts")
        loop["plots"].insert(0, "verify_leaderboard.png")
    if params.env_stiffness == 0 and params.env_damping == 0:
        loop["free_space_note"] = ("In free space F_e = 0, so the force RMS there is the RMS of the operator force "
                                   "F_h (equal for every channel without operator impedance); the contact and "
                                   "operator-impedance conditions tell the channels apart in force.")
    return loop


# verify's defaults, teleop_jax/verify/default.toml (package data; found from the package root, so
# that reading it imports nothing of `teleop_jax.verify`, hence no JAX, for `teleop-jax --help`)
DEFAULTS = read_package_toml("teleop_jax", "verify", "default.toml")
SIZES = {k: float(v) if k.endswith("_s") else int(v) for k, v in DEFAULTS["sizes"].items()}   # of unset settings
QUICK_ROLLOUTS = SIZES["quick_rollouts"]    # verify --quick: closed-loop rollouts per condition
QUICK_DURATION_S = SIZES["quick_duration_s"]   # verify --quick: closed-loop rollout length (at most the dataset's)


def passive_shares_line(result: dict) -> str:
    """'closed loop: the learned channel was passive in 50 % of its rollouts under <condition>; ...'"""
    parts = [f"{100 * r['share_passive']:.0f} % of its rollouts under {r['condition']}"
             for r in result["closed_loop"]["rows"] if r["channel"] == "learned"]
    return "closed loop: the learned channel was passive in " + "; ".join(parts)


def sizes_of(sizes, cfg, quick: bool, causal: bool) -> dict:
    """(rollouts, seconds) of the main and the extra closed-loop conditions: the settings, and for
    those unset the sizes of teleop_jax/verify/default.toml."""
    rollouts, duration, extra_rollouts, extra_duration = sizes
    if quick:
        main = (rollouts or QUICK_ROLLOUTS, duration or min(QUICK_DURATION_S, cfg.duration))
        extra = main
    elif causal:
        main = (rollouts or SIZES["main_rollouts"], duration or SIZES["main_duration_s"])
        extra = (extra_rollouts or SIZES["extra_rollouts"], extra_duration or SIZES["extra_duration_s"])
    else:       # the paper recipe's window channel is slow in the loop (docs/verify.md)
        main = (rollouts or SIZES["paper_rollouts"], duration or cfg.duration)
        extra = (extra_rollouts or main[0], extra_duration or main[1])
    return {"main": main, "extra": extra}

