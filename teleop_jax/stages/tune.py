"""Stage `tune`: an Optuna study of one learner, resumable, its best parameters for `train --params`."""

from __future__ import annotations

import sys
import warnings
from pathlib import Path

from .. import recipes
from ..errors import UserError
from ..io.atomic import check_output
from ..io.files import make_dirs
from ..progress import printer


def tune(data, out, *, learner: str = "cnn_lstm", trials: int, recipe: str = "causal", preset: str = "small",
         storage: str | None = None, study: str | None = None, window: int | None = None, stride: int | None = None,
         seed: int | None = None, heartbeat: int = 30, overwrite: bool = False, quiet: bool = False) -> dict:
    """Run the Optuna study of one learner until it holds `trials` complete trials (a rerun continues
    it) and write the best parameters to `out` (JSON, or TOML for a .toml name) for `train --params`.
    `recipe`: ``causal`` tunes a member of the network-causal channel (`teleop_jax.learned.tune`),
    ``paper`` a base learner of the paper's recipe. The storage defaults to
    ``sqlite:///<out's folder>/optuna.db``."""
    import jax
    import optuna

    from ..ensemble import run as runlib
    from ..ensemble import tuning

    if learner not in tuning.TUNABLE:
        raise UserError(f"unknown learner {learner!r}; choose from {', '.join(tuning.TUNABLE)}")
    the_recipe = recipes.named(recipe)
    if trials < 1:
        raise UserError(f"trials must be >= 1, got {trials}")
    out = check_output(out, overwrite=overwrite, what="best-parameters file")
    url = storage or f"sqlite:///{out.parent / 'optuna.db'}"
    if url.startswith("sqlite:///"):
        check_output(Path(url[len("sqlite:///"):]), overwrite=True, what="study storage")
        make_dirs(Path(url[len("sqlite:///"):]).parent)
    name = study or f"{the_recipe.study_prefix}{learner}"

    ds, prep = runlib.load_data(data, window, stride)
    bar = None

    def epoch(text):                        # every epoch on the bar: a trial takes minutes
        if bar is not None:
            bar.set_postfix_str(text)

    objective = the_recipe.objective(learner, preset, ds, prep, progress=epoch)

    optuna.logging.set_verbosity(optuna.logging.WARNING)
    handle = tuning.open_storage(url, heartbeat)
    the_study = tuning.load_or_create(handle, name, seed)
    before = tuning.n_complete(the_study)
    first = the_recipe.first_trial(learner, preset)
    if first is not None and not the_study.trials:
        # a new study starts from the preset's own settings: its best is never worse on the
        # objective than the untuned preset (a demo's two trials once returned a worse one)
        the_study.enqueue_trial(first)
    missing = trials - before
    printer(quiet)(f"study {name!r} in {tuning.safe_url(url)}: {before} complete trial(s), target {trials}")
    if missing > 0:
        if not quiet:
            from tqdm import tqdm

            bar = tqdm(total=missing, unit="trial", desc="tune: complete trials", file=sys.stderr, dynamic_ncols=True)
            bar.set_postfix_str("first trial: compiling")

        def count(study_, trial):
            # Each trial compiles its own programs, and every XLA:CPU executable keeps about ten
            # memory mappings; a long study would reach the kernel's limit (vm.max_map_count, 65 530
            # by default) and crash in LLVM. The next trial's shapes differ anyway: drop them.
            jax.clear_caches()
            if bar is not None and trial.state == optuna.trial.TrialState.COMPLETE:
                bar.update(1)
                bar.set_postfix_str(f"best {study_.best_value:.4g}")

        callbacks = [optuna.study.MaxTrialsCallback(trials, states=(optuna.trial.TrialState.COMPLETE,)), count]
        try:
            with warnings.catch_warnings():
                warnings.simplefilter("ignore", optuna.exceptions.ExperimentalWarning)
                # at most 3 attempts per missing trial (pruned or failed ones do not count as complete)
                the_study.optimize(objective, n_trials=3 * missing, callbacks=callbacks, catch=(),
                                   show_progress_bar=False, gc_after_trial=False)
        finally:
            if bar is not None:
                bar.close()
    complete = tuning.n_complete(the_study)
    if complete == 0:
        raise UserError(f"study {name!r} holds no complete trial (all pruned or failed)")
    body = tuning.write_best(the_study, learner, preset, out, url, recipe, the_recipe.best_params)
    body["complete_trials"] = complete
    return body
