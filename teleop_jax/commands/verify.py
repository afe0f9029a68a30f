"""`teleop-jax verify RUN`: Lipschitz and passivity evidence for a run, and its stack in the closed loop."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..errors import UserError


def add_parser(sub) -> None:
    p = sub.add_parser("verify", help="Lipschitz / passivity evidence of a training run, and its stack in the loop",
                       description="Rebuild the run's stacked predictor as one JAX function (checked against the "
                                   "libraries' own predictions), compute the paper's Lipschitz estimate and "
                                   "passivity ratio on the test meta-features, Jacobian spectral norms of the "
                                   "networks, ω(δ) of the tree models, and roll the stack out as the channel of the "
                                   "simulator on held-out operator inputs (with and without the passivity "
                                   "controller, next to the modified wave channel). Writes verify.json, verify.md "
                                   "and PNG plots. See docs/verify.md.")
    p.add_argument("run_dir", metavar="RUN", help="run folder written by `teleop-jax train`")
    p.add_argument("--data", default=None, metavar="PATH.h5", help="dataset (default: the run's own, as recorded)")
    p.add_argument("--out", default=None, metavar="DIR", help="where the report goes (default: RUN)")
    p.add_argument("--quick", action="store_true",
                   help="subsample and shorten everything (about a minute on 2 cores)")
    p.add_argument("--rollouts", type=int, default=None,
                   help="closed-loop rollouts under the training disturbance (with --quick: also in contact); "
                        "default 4 with --quick, 1024 for a causal run, 16 for a paper-recipe run")
    p.add_argument("--duration", type=float, default=None,
                   help="their length in s (default 1 with --quick, 60 for a causal run, the dataset's trajectory "
                        "length for a paper-recipe run)")
    p.add_argument("--extra-rollouts", type=int, default=None,
                   help="rollouts per other condition (contact, ideal network, twice the delay, ten times the "
                        "noise, operator impedance); default 128 for a causal run (not run with --quick)")
    p.add_argument("--extra-duration", type=float, default=None, help="their length in s (default 20)")
    p.add_argument("--seed", type=int, default=0, help="seed of the sampling and of the held-out inputs")
    p.add_argument("--quiet", action="store_true", help="no progress lines")
    p.set_defaults(func=run)


def _plot_jacobians(jac: dict, path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = [(k, v["sigma_max"]) for k, v in jac.items()]
    fig, ax = plt.subplots(figsize=(8, 0.6 * len(rows) + 1.5))
    for i, (k, d) in enumerate(rows):
        ax.plot([d["p5"], d["p95"]], [i, i], "-", color="tab:blue", linewidth=4, alpha=0.5)
        ax.plot([d["p50"]], [i], "o", color="tab:blue")
        ax.plot([d["max"]], [i], "x", color="tab:red")
    ax.set_yticks(range(len(rows)), [k for k, _ in rows], fontsize=7)
    ax.set_xscale("log")
    ax.set_xlabel("σ_max of the Jacobian (bar p5–p95, dot median, x max)")
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _closed_loop(args, cfg, learned, sizes: dict, quick: bool, say, out: Path) -> dict:
    """The run's channel beside the modified wave channel, each with and without the controller,
    under the default conditions on held-out inputs: the main conditions at ``sizes["main"]``
    (rollouts, seconds), the others at ``sizes["extra"]``; the worst learned rollouts plotted."""
    from ..evaluate import Setup
    from ..learned.load import NOT_CAUSAL
    from ..plotting.closed_loop import plot_rollout_per_channel, plot_tracking
    from ..sim import params_from_dict
    from ..verify import closed_loop

    groups = dict(zip(("main", "extra"), closed_loop.default_conditions(cfg, quick)))
    channels = closed_loop.compared_channels(learned)
    params = params_from_dict(dict(cfg.params))
    force_seed = int(cfg.seed) + 10_000 + int(args.seed)
    loop = {"rows": [], "pc_effect": [], "force_seed": force_seed, "sizes": {},
            "notes": {} if learned.causal else {"learned": NOT_CAUSAL}, "plots": [], "seconds": 0.0}
    for group, conditions in groups.items():
        if not conditions:
            continue
        n_rollouts, duration = sizes[group]
        setup = Setup(duration=duration, dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                      noise_sample_time=cfg.noise_sample_time, noise_mode=cfg.noise_mode,
                      seed=int(cfg.seed) + 20_000 + args.seed)
        force = closed_loop.held_out_forces(cfg, n_rollouts, force_seed, setup.n_steps)
        part = closed_loop.run(channels, conditions, force, params, setup, progress=say)
        for r in part["rows"]:
            r["duration_s"] = duration
        loop["rows"] += part["rows"]
        loop["pc_effect"] += part["pc_effect"]
        loop["sizes"][group] = {"rollouts": n_rollouts, "duration_s": duration}
        loop["seconds"] += part["seconds"]
        for w in part["worst"]:
            name = f"verify_worst_rollout_{len(loop['plots'])}.png"
            plot_rollout_per_channel(w, out / name, title=f"worst learned rollout (#{w['index']} of {n_rollouts}) "
                                                          f"under {w['condition'].describe()}: every channel on "
                                                          "its inputs and draws")
            loop["plots"].append(name)
    plot_tracking(loop["rows"], out / "verify_tracking.png",
                  title="closed-loop tracking on held-out inputs (" + "; ".join(
                      f"{k}: {v['rollouts']} rollouts × {v['duration_s']:g} s" for k, v in loop["sizes"].items()) + ")")
    loop["plots"].append("verify_tracking.png")
    if params.env_stiffness == 0 and params.env_damping == 0:
        loop["free_space_note"] = ("In free space F_e = 0, so the force RMS there is the RMS of the operator force "
                                   "F_h (equal for every channel without operator impedance); the contact and "
                                   "operator-impedance conditions tell the channels apart in force.")
    return loop


def _sizes(args, cfg, quick: bool, causal: bool) -> dict:
    """(rollouts, seconds) of the main and the extra conditions."""
    if quick:
        main = (args.rollouts or 4, args.duration or min(1.0, cfg.duration))
        extra = main
    elif causal:
        main = (args.rollouts or 1024, args.duration or 60.0)
        extra = (args.extra_rollouts or 128, args.extra_duration or 20.0)
    else:       # the paper recipe's window channel is slow in the loop (docs/verify.md)
        main = (args.rollouts or 16, args.duration or cfg.duration)
        extra = (args.extra_rollouts or main[0], args.extra_duration or main[1])
    if min(main[0], extra[0]) < 1 or min(main[1], extra[1]) <= 0:
        raise UserError("--rollouts / --extra-rollouts must be >= 1 and --duration / --extra-duration > 0")
    return {"main": main, "extra": extra}


def _stage_timer(args):
    start = time.perf_counter()
    stages, last = {}, [start, None]

    def say(message):
        now = time.perf_counter()
        if last[1] is not None:
            stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
        last[0], last[1] = now, message.split(":")[0]
        if not args.quiet:
            print(f"verify: {message}", file=sys.stderr, flush=True)
    return say, stages, start


def run(args) -> int:
    from ..learned.load import recipe_of

    if recipe_of(args.run_dir) == "causal":
        return run_causal(args)
    return run_paper(args)


def run_causal(args) -> int:
    import jax

    from ..ensemble import run as runlib
    from ..evaluate import Setup
    from ..learned import run as causal
    from ..learned.data import causal_data
    from ..sim import SimConfig, params_from_dict
    from ..verify import causal as evidence
    from ..verify import closed_loop, report

    say, stages, start = _stage_timer(args)
    channel, manifest = causal.load(args.run_dir)
    info = manifest["dataset"]
    data = args.data or info["path"]
    if not Path(data).is_file():
        raise UserError(f"dataset {data} not found (pass --data: the run's dataset or one like it)")
    out = Path(args.out) if args.out else Path(args.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds, prep = runlib.load_data(data, info["window"], info["stride"])
    cfg = ds.config
    quick = bool(args.quick)
    sizes = _sizes(args, cfg, quick, causal=True)
    params = params_from_dict(dict(cfg.params))
    k_paper, k_jac = jax.random.split(jax.random.PRNGKey(args.seed))
    cdata = causal_data(ds, prep, manifest["config"]["n_folds"])
    main, _ = closed_loop.default_conditions(cfg, True)
    setup = Setup(duration=min(1.0, cfg.duration), dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                  noise_sample_time=cfg.noise_sample_time, noise_mode=cfg.noise_mode, seed=int(cfg.seed) + 30_000)
    say("equivalence: the channel in the loop against the trained sequence functions")
    force = closed_loop.held_out_forces(cfg, 4, int(cfg.seed) + 10_000 + int(args.seed), setup.n_steps)
    result = {"recipe": "causal", "run": str(args.run_dir), "dataset": str(data),
              "same_dataset": ds.meta["content_hash"] == info["content_hash"], "quick": quick, "seed": args.seed,
              "dt": float(cfg.dt), "equivalence": evidence.equivalence(channel, force, params, setup, main[0])}
    say("paper metrics: (Algorithm 6) on the combination of the test columns")
    result["paper_metrics"] = evidence.paper_metrics(channel, cdata, k_paper, 2_000 if quick else 10_000)
    say("Jacobians: of the streaming residuals")
    result["jacobians"] = evidence.jacobians(channel, cdata, k_jac, 16 if quick else 128)
    say("latency: of one loop step")
    result["latency"] = evidence.latency(channel, params, SimConfig(n_steps=1, dt=cfg.dt, max_delay=cfg.max_delay))
    result["closed_loop"] = _closed_loop(args, cfg, channel, sizes, quick, say, out)
    say("report")
    result["stage_s"], result["seconds"] = stages, time.perf_counter() - start
    result["plots"] = list(result["closed_loop"]["plots"])
    lines = [f"# Verification of run `{args.run_dir}` (network-causal recipe)", "",
             f"Dataset `{data}`; {'quick' if quick else 'full'} mode, seed {args.seed}, {result['seconds']:.1f} s.", ""]
    lines += evidence.markdown(result) + [""] + closed_loop.markdown(result["closed_loop"]) + [""]
    report.write(result, out, "\n".join(lines))
    _summary(args, out, result)
    return 0


def _summary(args, out, result) -> None:
    if args.quiet:
        return
    learned = [f"{100 * r['share_passive']:.0f} % under {r['condition']}" for r in result["closed_loop"]["rows"]
               if r["channel"] == "learned"]
    print(f"wrote {out / 'verify.json'}, verify.md: in closed loop the learned channel was passive in "
          + ", ".join(learned) + f"; {result['seconds']:.1f} s")


def run_paper(args) -> int:
    import jax
    import numpy as np

    from ..ensemble import run as runlib
    from ..ensemble.stacking import predict_stack
    from ..sim import params_from_dict
    from ..verify import closed_loop, report
    from ..learned.load import channel_of_run
    from ..verify.ensemble_jax import EnsembleJax

    say, stages, start = _stage_timer(args)
    stack, info, _ridge, _stored = runlib.read_run(args.run_dir)
    data = args.data or info["dataset"]["path"]
    if not Path(data).is_file():
        raise UserError(f"dataset {data} not found (pass --data: the run's dataset or one like it)")
    out = Path(args.out) if args.out else Path(args.run_dir)
    out.mkdir(parents=True, exist_ok=True)
    ds, prep = runlib.load_data(data, info["dataset"]["window"], info["dataset"]["stride"])
    scalers = runlib.Scalers(**info["scalers"])
    test = runlib.split(ds, prep, "test", scalers)
    same_data = ds.meta["content_hash"] == info["dataset"]["content_hash"]
    if not same_data and not args.quiet:
        print(f"note: {data} is not the run's dataset (content hash differs); its test split is used",
              file=sys.stderr)
    quick = bool(args.quick)
    key = jax.random.PRNGKey(args.seed)
    k_paper, k_stack, k_jac, k_mod = jax.random.split(key, 4)

    say(f"rebuilding the stack in JAX and checking it on {test.X.shape[0]} test windows")
    ens = EnsembleJax(stack)
    ref, ref_feats = predict_stack(stack, test.X, test.t, return_base=True)
    mine, feats = ens.predict(test.X, test.t, return_base=True)
    equivalence = {}
    for j, name in enumerate(stack.learner_names):
        a, b = feats[:, 2 * j:2 * j + 2], ref_feats[:, 2 * j:2 * j + 2]
        equivalence[name] = {"max_abs_diff": float(np.max(np.abs(a - b))), "max_abs_value": float(np.max(np.abs(b)))}
    meta_on_lib = np.asarray(jax.vmap(ens.meta)(jax.numpy.asarray(ref_feats)))
    equivalence["xgboost meta (on the library's meta-features)"] = {
        "max_abs_diff": float(np.max(np.abs(meta_on_lib - ref))), "max_abs_value": float(np.max(np.abs(ref)))}
    equivalence["stack"] = {"max_abs_diff": float(np.max(np.abs(mine - ref))), "max_abs_value": float(np.max(np.abs(ref)))}

    n_pairs = 2_000 if quick else 10_000
    say("paper metrics (Algorithm 6) and the sampled Lipschitz ratio of the stack")
    paper = report.paper_metrics(stack.meta.predict, ref_feats, k_paper, n_pairs)
    t_fixed = float(np.median(test.t))        # Prophet's clock held fixed: a function of the window alone
    stack_batch = lambda x: jax.numpy.asarray(ens.predict(np.asarray(x), np.full(x.shape[0], t_fixed))).reshape(-1, 2)
    stack_lip = report.sampled_lipschitz(stack_batch, test.X, k_stack, n_pairs)
    stack_lip["t_fixed"] = t_fixed

    rng = np.random.default_rng(args.seed)
    n_test = test.X.shape[0]
    n_jac = min(n_test, 32 if quick else n_test)
    rows = np.sort(rng.choice(n_test, n_jac, replace=False))
    say(f"Jacobians: spectral norms at {n_jac} windows")
    jac = report.jacobian_section(ens, test.X[rows], test.t[rows], k_jac, n_iter=30 if quick else 50)
    n_mod = min(n_test, 64 if quick else 256)
    mrows = np.sort(rng.choice(n_test, n_mod, replace=False))
    say(f"modulus: of continuity of the trees at {n_mod} points")
    modulus = report.modulus_section(ens, test.X[mrows], test.t[mrows], ref_feats[mrows], k_mod,
                                     n_directions=4 if quick else 8)
    say("latency: of one stack call")
    lat = report.latency(ens, test.X[0], test.t[0], n_calls=100 if quick else 500)

    cfg = ds.config
    if abs(cfg.sample_time - cfg.dt) > 1e-15:
        raise UserError(f"the dataset was decimated (sample time {cfg.sample_time} s, dt {cfg.dt} s); the learned "
                        "channel sees one row per simulator step, so closed-loop checks need decimate = 1")
    loop = _closed_loop(args, cfg, channel_of_run(str(args.run_dir), cfg.dt), _sizes(args, cfg, quick, False), quick,
                        say, out)
    plots = list(loop["plots"])
    _plot_jacobians(jac, out / "verify_jacobians.png")
    plots.append("verify_jacobians.png")

    say("report")
    result = {"stage_s": stages, "run": str(args.run_dir), "dataset": str(data), "same_dataset": same_data,
              "quick": quick, "seed": args.seed,
              "n_test": int(n_test), "n_jacobian": int(n_jac), "window": int(stack.window), "dt": float(cfg.dt),
              "equivalence": equivalence, "paper_metrics": paper, "stack_lipschitz": stack_lip,
              "jacobians": jac, "modulus": modulus, "latency": lat, "closed_loop": loop, "plots": plots,
              "seconds": time.perf_counter() - start}
    report.write(result, out)
    if not args.quiet:
        L = paper["lipschitz_estimate"]
        print(f"Avg. Lipschitz (sampled, lower bound) {L['avg']:.4g}, passivity ratio "
              f"{100 * paper['passivity_ratio']['value']:.1f} % (sample-wise non-expansiveness)")
        _summary(args, out, result)
    return 0
