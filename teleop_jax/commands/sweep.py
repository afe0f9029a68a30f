"""`teleop-jax sweep CONFIG`: a grid of delay, jitter, noise and stiffness, channels side by side."""

from __future__ import annotations

import dataclasses
import hashlib
import json
import time
from pathlib import Path



def add_parser(sub) -> None:
    p = sub.add_parser("sweep", help="sweep delay / jitter / noise / stiffness over the channels, with resume",
                       description=__doc__.splitlines()[0])
    p.add_argument("config", help="a sweep TOML file (see sweeps/small.toml)")
    p.add_argument("--out", default="runs/sweep", help="output folder (default runs/sweep)")
    p.add_argument("--fresh", action="store_true", help="ignore finished groups of an earlier run")
    p.set_defaults(func=run)


def _group_file(out: Path, channel: str, stiffness: float) -> Path:
    return out / "groups" / f"{channel}__Ke{stiffness:g}.json"


def run(args) -> int:
    from ..io.atomic import write_text
    from ..sweep import load_sweep_config, run_group

    config = load_sweep_config(args.config)
    out = Path(args.out)
    settings = json.dumps(dataclasses.asdict(config), sort_keys=True)
    digest = hashlib.sha256(settings.encode()).hexdigest()[:16]
    groups = [(c, k) for c in config.channels for k in config.env_stiffness]
    rows, start = [], time.perf_counter()
    for index, (channel, stiffness) in enumerate(groups, 1):
        path = _group_file(out, channel, stiffness)
        if path.exists() and not args.fresh:
            try:
                saved = json.loads(path.read_text())
            except json.JSONDecodeError:
                saved = {}
            if saved.get("config_hash") == digest:
                rows += saved["rows"]
                print(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: done earlier, kept", flush=True)
                continue
        tick = time.perf_counter()
        group_rows = run_group(config, channel, stiffness)
        write_text(path, json.dumps({"config_hash": digest, "rows": group_rows}, indent=1))
        rows += group_rows
        n_traj = len(config.conditions()) * config.n_inputs
        print(f"[sweep {index}/{len(groups)}] {channel}, K_e={stiffness:g}: {n_traj} rollouts of "
              f"{config.duration:g} s in {time.perf_counter() - tick:.1f} s", flush=True)
    result = {"config": dataclasses.asdict(config), "config_hash": digest, "rows": rows,
              "wall_s": time.perf_counter() - start}
    write_text(out / "sweep.json", json.dumps(result, indent=1))
    write_text(out / "sweep.md", _markdown(config, rows))
    _plot(config, rows, out)
    print(f"[sweep] wrote {out / 'sweep.json'}, {out / 'sweep.md'} and plots")
    return 0


def _markdown(config, rows) -> str:
    lines = ["# Sweep", "",
             f"{config.n_inputs} operator inputs (`{config.force}`) of {config.duration:g} s per condition, "
             f"noise mode {config.noise_mode}. Position and force tracking are RMS of x_m − x_s and F_h − F_e over "
             "healthy rollouts; min E is the lowest channel energy over all rollouts and samples (< 0: not passive); "
             "passive is the share of rollouts whose energy never went negative.", "",
             "| channel | K_e | delay [s] | jitter var [s²] | noise power | position RMS [m] | force RMS [N] "
             "| min E [J] | passive | diverged |", "|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['channel']} | {r['env_stiffness']:g} | {r['delay']:g} | {r['jitter_variance']:g} "
                     f"| {r['noise_power']:g} | {r['position_rms_m']:.4g} | {r['force_rms_N']:.4g} "
                     f"| {r['min_energy_J']:.3g} | {r['share_passive']:.0%} | {r['share_diverged']:.0%} |")
    return "\n".join(lines) + "\n"


def _plot(config, rows, out: Path, names=("sweep.png",)) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for channel in config.channels:
        for jitter in config.jitter_variances:
            for power in config.noise_powers:
                sel = [r for r in rows if r["channel"] == channel and r["jitter_variance"] == jitter
                       and r["noise_power"] == power and r["env_stiffness"] == config.env_stiffness[0]]
                if not sel:
                    continue
                label = f"{channel}, var {jitter:g}, P {power:g}"
                axes[0].plot([r["delay"] for r in sel], [r["position_rms_m"] for r in sel], "o-", label=label)
                axes[1].plot([r["delay"] for r in sel], [r["share_passive"] for r in sel], "o-", label=label)
    axes[0].set(xlabel="nominal delay [s]", ylabel="position tracking RMS [m]", yscale="log")
    axes[1].set(xlabel="nominal delay [s]", ylabel="share of passive rollouts", ylim=(-0.05, 1.05))
    for ax in axes:
        ax.grid(alpha=0.3)
    axes[1].legend(fontsize=6, loc="best")
    fig.suptitle(f"sweep at K_e = {config.env_stiffness[0]:g} N/m")
    fig.tight_layout()
    for name in names:
        fig.savefig(out / name, dpi=110)
    plt.close(fig)
