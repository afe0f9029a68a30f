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
    p.add_argument("--rollouts", type=int, default=None, help="closed-loop rollouts per condition (default 4 quick, 16)")
    p.add_argument("--duration", type=float, default=None,
                   help="closed-loop rollout length in s (default: 1 quick, else the dataset's trajectory length)")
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


def _closed_loop(args, cfg, learned, n_rollouts: int, duration: float, quick: bool, say, out: Path) -> dict:
    """The run's channel beside the modified wave channel, each with and without the controller,
    under the default conditions, on held-out inputs; the worst learned rollouts plotted."""
    from ..evaluate import Setup
    from ..learned.load import NOT_CAUSAL
    from ..plotting.closed_loop import plot_rollout_per_channel, plot_tracking
    from ..sim import params_from_dict
    from ..verify import closed_loop

    main, extra = closed_loop.default_conditions(cfg, quick)
    conditions = main + extra
    setup = Setup(duration=duration, dt=cfg.dt, jitter_sample_time=cfg.jitter_sample_time,
                  noise_sample_time=cfg.noise_sample_time, noise_mode=cfg.noise_mode, seed=int(cfg.seed) + 20_000 + args.seed)
    force_seed = int(cfg.seed) + 10_000 + int(args.seed)
    force = closed_loop.held_out_forces(cfg, n_rollouts, force_seed, setup.n_steps)
    channels = closed_loop.compared_channels(learned)
    loop = closed_loop.run(channels, conditions, force, params_from_dict(dict(cfg.params)), setup, progress=say)
    for r in loop["rows"]:
        r["duration_s"] = duration
    loop["force_seed"] = force_seed
    loop["notes"] = {} if learned.causal else {"learned": NOT_CAUSAL}
    plots = []
    for i, w in enumerate(loop.pop("worst")):
        name = f"verify_worst_rollout_{i}.png"
        c = w["condition"]
        plot_rollout_per_channel(w, out / name, title=f"worst learned rollout (#{w['index']}) under {c.describe()}: "
                                                       "every channel on its inputs and draws")
        plots.append(name)
    plot_tracking(loop["rows"], out / "verify_tracking.png", title=f"closed-loop tracking, {n_rollouts} held-out "
                                                                     f"rollouts × {duration:g} s per condition")
    plots.append("verify_tracking.png")
    loop["plots"] = plots
    return loop


def run(args) -> int:
    import jax
    import numpy as np

    from ..ensemble import run as runlib
    from ..ensemble.stacking import predict_stack
    from ..sim import params_from_dict
    from ..verify import closed_loop, report
    from ..learned.load import channel_of_run
    from ..verify.ensemble_jax import EnsembleJax

    start = time.perf_counter()
    stages, last = {}, [start, None]

    def say(message):
        now = time.perf_counter()
        if last[1] is not None:
            stages[last[1]] = stages.get(last[1], 0.0) + now - last[0]
        last[0], last[1] = now, message.split(":")[0]
        if not args.quiet:
            print(f"verify: {message}", file=sys.stderr, flush=True)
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
    n_roll = args.rollouts or (4 if quick else 16)
    duration = args.duration or (min(1.0, cfg.duration) if quick else cfg.duration)
    if n_roll < 1 or duration <= 0:
        raise UserError("--rollouts must be >= 1 and --duration > 0")
    loop = _closed_loop(args, cfg, channel_of_run(str(args.run_dir), cfg.dt), n_roll, duration, quick, say, out)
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
        learned = [f"{100 * r['share_passive']:.0f} % under {r['condition']}" for r in loop["rows"]
                   if r["channel"] == "learned"]
        print(f"wrote {out / 'verify.json'}, verify.md: Avg. Lipschitz (sampled, lower bound) {L['avg']:.4g}, "
              f"passivity ratio {100 * paper['passivity_ratio']['value']:.1f} %; in closed loop the learned channel "
              f"was passive in " + ", ".join(learned) + f"; {result['seconds']:.1f} s")
    return 0
