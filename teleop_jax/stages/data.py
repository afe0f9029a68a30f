"""Stage `data`: generate a dataset, its summary, figures and report."""

from __future__ import annotations

import sys
import time
from pathlib import Path

from ..errors import UserError
from ..io.atomic import check_output, write_text


def generate_data(config, out, *, overwrite: bool = False, plot_dir=None, report=None, progress: bool = True,
                  devices: int | None = None, compression: str = "gzip") -> dict:
    """Generate the dataset of `config` into `out` (HDF5); returns its `data info` summary. With
    `plot_dir`, the split figure and an ideal-vs-disturbed overlay go there; with `report`, a
    Markdown report of the summary and the figures is written to that path."""
    from ..data.dataset import format_summary, generate_dataset, summarize

    out = check_output(out, overwrite=overwrite, what="dataset")
    if report is not None:
        check_output(report, overwrite=True, what="report")
    update, close = _generate_progress(config, progress)
    timings: dict = {}
    try:
        generate_dataset(config, out, n_devices=devices, compression=compression, overwrite=overwrite,
                         progress=update, timings=timings)
    finally:
        close()
    summary = summarize(out)
    summary["timings_s"] = {k: round(v, 3) for k, v in timings.items()}
    if plot_dir is not None:
        summary["figures"] = data_figures(out, Path(plot_dir))
    if report is not None:
        report = Path(report)
        figures = [Path(f) for f in summary.get("figures", [])]
        lines = [f"# Dataset `{out.name}`", "", "`teleop-jax data info` of the file:", "", "```",
                 format_summary(summary), "```", ""]
        for fig in figures:
            rel = fig.relative_to(report.parent) if fig.is_relative_to(report.parent) else fig
            lines += [f"![{fig.stem}]({rel})", ""]
        write_text(report, "\n".join(lines))
    if summary["healthy_trajectories"] == 0:
        raise UserError(f"every one of the {summary['trajectories']} trajectories diverged "
                        f"(ideal {summary['diverged']['ideal']}, disturbed {summary['diverged']['disturbed']}): "
                        "the loop is unstable with these parameters; the dataset holds no windows")
    return summary


def _generate_progress(config, enabled: bool):
    if not enabled:
        return None, lambda: None
    from tqdm import tqdm

    bar = tqdm(total=config.n_trajectories, unit="traj", desc="generate", file=sys.stderr, dynamic_ncols=True)
    start = time.perf_counter()
    done = {"steps": 0}

    def update(n_traj, n_steps):
        done["steps"] += n_steps
        bar.update(n_traj)
        rate = done["steps"] / max(time.perf_counter() - start, 1e-9)
        bar.set_postfix_str(f"{rate / 1e6:.2f} M steps/s")

    return update, bar.close


def data_figures(path: Path, folder: Path) -> list[str]:
    """The split figure and the overlay of trajectory 0 of a dataset, as PNGs in `folder`."""
    from ..data.dataset import load_dataset
    from ..data.windows import band_bounds
    from ..plotting.data import plot_overlay, plot_splits

    ds = load_dataset(path, verify=False)
    c = ds.config
    inputs, targets, names_in, names_out = ds.learning_arrays()
    bands = band_bounds(c.n_trajectories * c.n_records, c.test_fraction, c.validation_fraction, c.n_folds)
    stem = Path(path).stem
    split_png, overlay_png = folder / f"{stem}_splits.png", folder / f"{stem}_overlay.png"
    plot_splits(inputs, targets, bands, c.sample_time, split_png, names_in, names_out,
                title=f"{stem}: {c.n_trajectories} trajectories x {c.duration:g} s, noise power {c.noise_power:g}")
    plot_overlay(ds.arrays, c.sample_time, 0, overlay_png,
                 title=f"{stem}: trajectory 0 ({ds.kind_names[int(ds.kinds[0])]}), ideal vs disturbed",
                 status=int(ds.arrays["status/disturbed"][0]), dt=c.dt)
    return [str(split_png), str(overlay_png)]
