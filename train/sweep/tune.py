"""Ray Tune under ``cf-sweep``: the search space, search algorithm and scheduler, the trainable,
and a fit that resumes a killed sweep with ``Tuner.restore``.

Tune's experiment lives in ``DIR/tune/NAME`` (``RunConfig(storage_path=DIR/tune)``). Each trial
is named ``trial_NNNN`` by the order the search algorithm created it, so the names, and with
them the trial folders ``DIR/trials/trial_NNNN`` of ``train.sweep.trial``, are the same in a
restored sweep. The trainer itself is reached only through ``train.sweep.trial``.
"""

from __future__ import annotations

import functools
import itertools
import math
from pathlib import Path
from typing import Any

from train.sweep import trial as sweep_trial
from train.sweep.config import SweepConfig

METRIC, MODE = "val_score", "max"
"""What the search algorithm and the scheduler optimise: ``sweep_trial.selection_score`` of the
model a trial has selected so far on validation."""
TIME_ATTR = "evaluation"
"""The scheduler's clock: evaluations done (the same count in a resumed trial)."""
TUNE_FOLDER, TRIALS_FOLDER = "tune", "trials"


def param_space(cfg: SweepConfig) -> dict[str, Any]:
    """Tune's ``param_space``: the fixed values, and one Tune domain per swept key."""
    from ray import tune

    space: dict[str, Any] = dict(cfg.fixed)
    for p in cfg.space:
        if p.kind == "uniform":
            space[p.name] = tune.uniform(*p.values)
        elif p.kind == "loguniform":
            space[p.name] = tune.loguniform(*p.values)
        elif p.kind == "randint":
            space[p.name] = tune.randint(*p.values)
        elif p.kind == "grid" or (p.kind == "list" and cfg.algorithm == "grid"):
            space[p.name] = tune.grid_search(list(p.values))
        else:  # a choice, or a plain list under random / optuna: one value drawn per trial
            space[p.name] = tune.choice(list(p.values))
    return space


def expected_trials(cfg: SweepConfig) -> int:
    """Trials the sweep will create: the grid's size times ``num_samples``."""
    gridded = [p for p in cfg.space if p.kind == "grid" or (p.kind == "list" and cfg.algorithm == "grid")]
    return math.prod(len(p.values) for p in gridded) * cfg.num_samples


def horizon(cfg: SweepConfig) -> int:
    """The most evaluations any trial reports (ASHA's ``max_t``)."""
    keys = ("preset", "episodes", "evals_per_episode")
    options = []
    for k in keys:
        p = next((p for p in cfg.space if p.name == k), None)
        if p is None:
            options.append([cfg.fixed[k]] if k in cfg.fixed else [None])
        else:
            options.append(list(p.values) if p.kind not in ("randint",) else [p.values[1] - 1])
    combos = ({k: v for k, v in zip(keys, combo) if v is not None} for combo in itertools.product(*options))
    return max(sweep_trial.total_evaluations(c) for c in combos)


def _search_alg(cfg: SweepConfig):
    """Tune's grid/random generator (seeded, so a sweep draws the same trials every time), or
    Optuna's TPE limited to ``max_concurrent`` suggestions in flight."""
    if cfg.algorithm == "optuna":
        from ray.tune.search import ConcurrencyLimiter
        from ray.tune.search.optuna import OptunaSearch

        search = OptunaSearch(seed=cfg.search_seed)
        return ConcurrencyLimiter(search, cfg.max_concurrent) if cfg.max_concurrent else search
    from ray.tune.search import BasicVariantGenerator

    return BasicVariantGenerator(random_state=cfg.search_seed, max_concurrent=cfg.max_concurrent or 0)


def _scheduler(cfg: SweepConfig):
    if cfg.scheduler != "asha":
        return None
    from ray.tune.schedulers import ASHAScheduler

    # One past the last evaluation: ASHA stops every trial that reaches max_t, and a trial must
    # live past its last evaluation to score its selected model on test and write its row.
    return ASHAScheduler(time_attr=TIME_ATTR, max_t=horizon(cfg) + 1, grace_period=cfg.grace_period,
                         reduction_factor=cfg.reduction_factor)


def trial_name(trial, first: int = 0) -> str:
    """``trial_NNNN``, from 0: the trial's number in the search algorithm's order (its tag's
    prefix, which Tune's grid/random generator counts from 0 and its searcher wrapper from 1)."""
    number = str(trial.experiment_tag).split("_", 1)[0]
    return f"trial_{int(number) - first:04d}" if number.isdigit() else f"trial_{trial.trial_id}"


def _trainable(params: dict[str, Any], data: sweep_trial.TrialData | None = None, trials_dir: str = "") -> None:
    """One trial: train through the adapter, reporting each evaluation, then the final row."""
    from ray import tune

    run_dir = Path(trials_dir) / tune.get_context().get_trial_name()
    final = sweep_trial.run_trial(params, data, run_dir, report=tune.report)
    tune.report({**final, TIME_ATTR: final["evaluations"]})


class _Progress:
    """A progress bar over trials on the driver (a ``tune.Callback``). The bar is not pickled with
    the experiment: a restored sweep draws a new one, counting the trials already done."""

    def __init__(self, total: int, enabled: bool) -> None:
        self.total, self.enabled, self.bar = total, enabled, None

    def __getstate__(self) -> dict:
        return {"total": self.total, "enabled": self.enabled, "bar": None}

    def open(self) -> None:
        from tqdm.auto import tqdm

        self.bar = tqdm(total=self.total, unit="trial", desc="cf-sweep", disable=not self.enabled, dynamic_ncols=True)

    def done(self, trials, trial, how: str) -> None:
        if self.bar is None:
            self.open()
        self.bar.n = sum(t.status in ("TERMINATED", "ERROR") for t in trials) + (trial.status not in
                                                                                 ("TERMINATED", "ERROR"))
        self.bar.set_postfix_str(f"{trial} {how}")

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()


def _callback(total: int, enabled: bool):
    from ray import tune

    class Progress(_Progress, tune.Callback):
        def setup(self, *args, **info):
            self.open()

        def on_trial_complete(self, iteration, trials, trial, **info):
            self.done(trials, trial, "done")

        def on_trial_error(self, iteration, trials, trial, **info):
            self.done(trials, trial, "error")

        def on_experiment_end(self, trials, **info):
            self.close()

    return Progress(total, enabled)


def start_ray(address: str | None, num_cpus: int | None, object_store_mb: int, verbose: bool) -> None:
    """A local Ray on this machine (no cluster, nothing else to start), or the cluster at ``address``."""
    import logging

    import ray

    common = {"log_to_driver": verbose, "logging_level": logging.INFO if verbose else logging.WARNING}
    if address:  # a cluster is sized and configured by its own `ray start`
        ray.init(address=address, **common)
    else:
        # "local": a new Ray of our own, even where `ray start` left a cluster on this machine
        # (plain ray.init() would join that one)
        ray.init(address="local", num_cpus=num_cpus, object_store_memory=object_store_mb * 2**20,
                 include_dashboard=False, **common)


def fit(cfg: SweepConfig, data: sweep_trial.TrialData, out: Path, *, progress: bool = True):
    """Run the sweep, or resume it from ``out``; returns (Tune's ResultGrid, {trial name: status})."""
    from ray import tune

    out = Path(out).resolve()
    storage, trials_dir = out / TUNE_FOLDER, out / TRIALS_FOLDER
    trials_dir.mkdir(parents=True, exist_ok=True)
    trainable = tune.with_resources(
        tune.with_parameters(_trainable, data=data, trials_dir=str(trials_dir)),
        {"cpu": cfg.cpus_per_trial, "gpu": cfg.gpus_per_trial})
    exp_dir = storage / cfg.name
    if tune.Tuner.can_restore(exp_dir):
        tuner = tune.Tuner.restore(str(exp_dir), trainable, resume_unfinished=True, resume_errored=False,
                                   restart_errored=True, param_space=param_space(cfg))
    else:
        name = functools.partial(trial_name, first=1 if cfg.algorithm == "optuna" else 0)
        tuner = tune.Tuner(
            trainable, param_space=param_space(cfg),
            tune_config=tune.TuneConfig(metric=METRIC, mode=MODE, search_alg=_search_alg(cfg),
                                        scheduler=_scheduler(cfg), num_samples=cfg.num_samples,
                                        trial_name_creator=name, trial_dirname_creator=name,
                                        # one worker process (Ray, torch imported) serves trial after trial
                                        reuse_actors=True),
            run_config=tune.RunConfig(name=cfg.name, storage_path=str(storage), verbose=0,
                                      callbacks=[_callback(expected_trials(cfg), progress)]))
    results = tuner.fit()
    analysis = tune.ExperimentAnalysis(str(exp_dir))
    return results, {str(t): t.status for t in analysis.trials}
