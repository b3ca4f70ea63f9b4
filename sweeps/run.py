"""The sweep service: ``python sweeps/run.py --suite SUITE [--ablation ...] [--resume]``.

Expands the paper's grids over tasks, algorithms and seeds, runs every trial on Ray Tune (a
local 2-core Ray or an existing cluster via ``--address``), logs to MLflow from the driver,
and prints the sweep's table (mean ± std over seeds). Everything the user can get wrong is
checked before Ray starts a trial.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
import time
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from preforl.errors import ConfigError, PreforlError  # noqa: E402
from sweeps.cli import campaign_parser, parser  # noqa: E402
from sweeps.describe import (  # noqa: E402
    TABLE_METRICS,
    CampaignContext,
    format_table,
    start_line,
    sweep_callback,
    table_notes,
    table_parameters,
    write_report,
)
from sweeps.outcome import INTERRUPTED, sweep_exit_code  # noqa: E402
from sweeps.plan import SweepPlan, plan_sweep  # noqa: E402
from sweeps.preflight import (  # noqa: E402
    check_datasets,
    checked_tracking_uri,
    generated_datasets,
    ray_address,
    start_ray,
    tracking_uri_of,
    worker_logs,
    writable_folder,
)
from sweeps.space import TrialSpec  # noqa: E402
from sweeps.tune_state import (  # noqa: E402
    fit_through_memory_kills,
    put_trials_in_plan_order,
    tune_state_saved,
)
from tracking.mlflow_logger import TrackingError, make_client  # noqa: E402
from tracking.ui import ui_lines  # noqa: E402

if TYPE_CHECKING:
    from mlflow import MlflowClient

    from sweeps.campaign import CampaignArchive

__all__ = ["main", "parser", "run_campaign", "run_sweep"]


def main(argv: list[str] | None = None, trainable: Any = None) -> int:
    args = parser().parse_args(argv)
    try:
        if args.campaign:
            return run_campaign(args, trainable)
        if not args.suite:
            raise ConfigError("pass --suite SUITE (or --campaign NAME)")
        if args.only:
            raise ConfigError("--only picks sweeps of a campaign; pass --campaign NAME too")
        return run_sweep(args, trainable)
    except PreforlError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2


def _tune_rounds(args: argparse.Namespace, plan: SweepPlan, storage: Path, report_dir: Path,
                 tracking_uri: str, trainable: Any,
                 campaign: CampaignContext | None = None) -> int:
    """The sweep's trials, then with ``--until-decided`` its rounds (``sweeps/rounds.py``)."""
    code = _tune(args, plan, storage, report_dir, tracking_uri, trainable, campaign)
    if not args.until_decided or code != 0:
        return code
    from sweeps.rounds import run_rounds

    return run_rounds(args, plan, storage, report_dir, tracking_uri, lambda round_args, added: _tune(
        round_args, added, storage, report_dir, tracking_uri, trainable, campaign))


def run_sweep(args: argparse.Namespace, trainable: Any = None) -> int:
    plan = plan_sweep(args)
    if args.dry_run:
        return _dry_run(args, [plan])
    address = ray_address(args)
    if not address:  # a local Ray's trials read this machine's datasets (a cluster's nodes: theirs)
        check_datasets([(plan.suite, plan.tasks)])
    storage = writable_folder(args.storage or "runs/ray", "--storage")
    state = storage / plan.experiment
    if args.resume and not state.exists():
        raise PreforlError(f"nothing to resume: no sweep {plan.experiment!r} in {storage}; drop "
                           f"--resume to start it")
    if not args.resume and state.exists():
        raise PreforlError(f"sweep {plan.experiment!r} already exists in {storage}; pass --resume "
                           f"to continue it, or --experiment NEW to start another")
    report_dir = writable_folder(  # checked now, written at the end
        args.report_dir or storage.parent / "reports" / plan.experiment, "--report-dir")
    tracking_uri = checked_tracking_uri(args)
    start_ray(address, args.num_cpus)
    return _tune_rounds(args, plan, storage, report_dir, tracking_uri, trainable)


def run_campaign(args: argparse.Namespace, trainable: Any = None) -> int:
    """Every sweep of the campaign in order (finished ones skipped, a stopped one resumed),
    then one report over all of them."""
    from sweeps.campaign import CampaignArchive, CampaignState, load_campaign

    if args.suite:
        raise ConfigError("--campaign runs the sweeps its file lists; drop --suite (and the "
                          "other sweep options) or drop --campaign")
    campaign = load_campaign(args.campaign)
    selected = campaign.select(args.only)
    runs = []
    for sweep in campaign.sweeps:
        try:
            sweep_args = campaign_parser().parse_args([*sweep.argv, "--experiment",
                                                         sweep.experiment])
            plan = plan_sweep(sweep_args)
        except PreforlError as error:
            raise ConfigError(f"{campaign.path}: sweep {sweep.name!r}: {error}") from None
        for name in ("num_cpus", "cpus_per_trial", "eval_workers", "gpus_per_trial",
                     "max_failures", "address", "tracking_uri", "storage", "dry_run", "verbose"):
            setattr(sweep_args, name, getattr(args, name))
        runs.append((sweep, sweep_args, plan))
    storage = Path(args.storage or "runs/ray").expanduser().resolve()
    reports = storage.parent / "reports"
    report_dir = Path(args.report_dir or reports / campaign.name).expanduser().resolve()
    state = CampaignState(storage, campaign.name)
    archive = CampaignArchive(report_dir)
    if args.dry_run:
        plans = [plan for sweep, _, plan in runs if sweep in selected]
        if args.resume:  # what a resume would run: finished sweeps and trials left out
            plans = _left_to_run(plans, archive.finished(campaign, state), archive,
                                 tracking_uri_of(args))
        return _dry_run(args, plans, campaign=campaign.name)
    address = ray_address(args)
    if not address:
        check_datasets((plan.suite, plan.tasks) for _, _, plan in runs)
    writable_folder(storage, "--storage")
    writable_folder(report_dir, "--report-dir")
    started = (state.exists or archive.experiments(campaign)
               or any((storage / s.experiment).exists() for s in campaign.sweeps))
    if args.resume and not started:
        raise PreforlError(f"nothing to resume: campaign {campaign.name!r} has not started in "
                           f"{storage} (nor left runs in {archive.folder}); drop --resume to "
                           f"start it")
    if not args.resume and started:
        raise PreforlError(f"campaign {campaign.name!r} has already started in {storage} (or "
                           f"{archive.folder}); pass --resume to continue it")
    tracking_uri = checked_tracking_uri(args)
    finished = archive.sync(campaign, state, tracking_uri)
    store = make_client(tracking_uri)  # read for the trials of sweeps restored from archives
    start_ray(address, args.num_cpus)
    status, ran = 0, []
    for number, (sweep, sweep_args, plan) in enumerate(runs, 1):
        heading = f"campaign {campaign.name}: sweep {number}/{len(runs)} {sweep.name}"
        if sweep.experiment in finished:
            print(f"{heading}: finished before, skipped", flush=True)
            continue
        if sweep not in selected:
            print(f"{heading}: not in --only, left for a later run", flush=True)
            continue
        sweep_args.resume = (storage / sweep.experiment).exists()
        if not sweep_args.resume and plan.search is None:  # a sweep restored from its archive
            left = archive.trials_left(plan.experiment, plan.trials, store)
            if len(left) < len(plan.trials):
                print(f"{heading}: {len(plan.trials) - len(left)} of its {len(plan.trials)} "
                      f"trials finished before (their runs are in the store), {len(left)} to "
                      f"run", flush=True)
                plan = replace(plan, trials=left)
            if not plan.trials:
                state.mark_finished(sweep.experiment)
                finished.append(sweep.experiment)
                archive.save(sweep, tracking_uri)
                continue
        print(f"{heading} ({len(plan.trials)} trials{', resumed' if sweep_args.resume else ''})"
              + (f"\n  why: {sweep.note}" if sweep.note else ""), flush=True)
        sweep_reports = writable_folder(reports / sweep.experiment, "--report-dir")
        code = _tune_rounds(sweep_args, plan, storage, sweep_reports, tracking_uri, trainable,
                            campaign=CampaignContext(campaign.name, campaign.experiments, report_dir,
                                                     sweep.note))
        if code == INTERRUPTED:  # Ctrl-C stops the campaign, not just its sweep
            print(f"{heading}: stopped; continue the campaign with --resume", flush=True)
            return code
        ran.append(sweep.experiment)
        if code == 0:
            state.mark_finished(sweep.experiment)
            finished.append(sweep.experiment)
            print(f"{heading}: its runs are kept in {archive.save(sweep, tracking_uri)}",
                  flush=True)
        status = max(status, code)
        # the campaign's report so far, after every sweep: a partial campaign, a partial report
        write_report(tracking_uri, campaign.in_order(finished + ran), report_dir)
    print("\n" + ui_lines(tracking_uri, campaign.experiments,
                          heading=f"campaign {campaign.name}'s experiments"))
    if not ran and finished:
        write_report(tracking_uri, campaign.in_order(finished), report_dir)
    return status


def _left_to_run(plans: list[SweepPlan], finished: list[str], archive: CampaignArchive,
                 tracking_uri: str) -> list[SweepPlan]:
    """``--resume --dry-run`` of a campaign: of each sweep not finished, the trials a resume
    would still run (``CampaignArchive.trials_left``); nothing is restored or written. A
    store it cannot read (none yet on a new machine, a server that is down) is said, and the
    archive alone is counted."""
    try:
        client: MlflowClient | None = make_client(tracking_uri, must_exist=True)
    except TrackingError as error:
        print(f"note: {error}; the finished trials are counted from the archive in "
              f"{archive.folder} alone", flush=True)
        client = None
    left = []
    for plan in plans:
        if plan.experiment not in finished:
            trials = (plan.trials if plan.search is not None else
                      archive.trials_left(plan.experiment, plan.trials, client))
            left.append(replace(plan, trials=trials))
    return left


def _dry_run(args: argparse.Namespace, plans: list[SweepPlan], campaign: str | None = None
             ) -> int:
    """Prints the trials, their count, the generated datasets not made yet and an estimated
    wall time on this machine; starts no Ray and no trial. What the trials need that this
    machine lacks (published datasets, the ResNet-50 weights) is a warning: a plan needs
    neither (``_need_warnings``)."""
    from preforl.data.minari_store import dataset_exists, datasets_root
    from sweeps.estimate import estimate_plans, hours_text

    estimate = estimate_plans(plans, cpus_per_trial=args.cpus_per_trial,
                              eval_workers=args.eval_workers, num_cpus=args.num_cpus)
    for plan in plans:
        print(f"sweep {plan.experiment}: {len(plan.trials)} trials, about "
              f"{estimate.sweep_wall(plan.experiment)}")
        for trial in plan.trials:
            print(f"  {trial.key}")
    total = sum(len(plan.trials) for plan in plans)
    print(f"{campaign or 'sweep'}: {total} trials")
    rounds = [plan for plan in plans if plan.most]
    if rounds:  # --until-decided: from no round added to every setting at --max-seeds
        most = [replace(plan, trials=list(plan.most)) if plan.most else plan for plan in plans]
        largest = estimate_plans(most, cpus_per_trial=args.cpus_per_trial,
                                 eval_workers=args.eval_workers, num_cpus=args.num_cpus)
        print(f"with --until-decided: at least {total} trials (about {hours_text(estimate.wall_s)}: "
              f"every verdict decided at the first look), at most "
              f"{sum(len(p.trials) for p in most)} (about {hours_text(largest.wall_s)}: every "
              f"setting to its --max-seeds)")
    datasets = generated_datasets((plan.suite, plan.trials) for plan in plans)
    if datasets:  # what the trials make on first use (the estimate leaves their time out)
        missing = [did for did in datasets if not dataset_exists(did)]
        print(f"generated datasets: {len(datasets)}, {len(missing)} of them not in "
              f"{datasets_root()} yet (each made by the first trial that reads it)")
        for did in missing:
            print(f"  {did}")
    print(estimate.summary())
    for warning in _need_warnings(plans):
        print(f"warning: {warning}", file=sys.stderr)
    return 0


def _need_warnings(plans: list[SweepPlan]) -> list[str]:
    """What the plans' trials need and this machine lacks, each as the real run says it: the
    published datasets not on disk (``check_datasets``, where a local Ray's run stops; a
    cluster's nodes need them instead), and ImageNet's ResNet-50 weights where a trial starts
    from them, missing or not a checkpoint (where each such trial fails; the estimate's probes
    use random weights, which cost the same)."""
    from preforl.resnet import ResNet50, load_imagenet_weights, needs_imagenet_weights

    warnings = []
    try:
        check_datasets((plan.suite, plan.tasks) for plan in plans)
    except PreforlError as error:
        warnings.append(str(error))
    if any(needs_imagenet_weights(trial.config(plan.suite)) for plan in plans
           for trial in plan.trials):
        try:
            load_imagenet_weights(ResNet50())
        except PreforlError as error:
            warnings.append(f"the trials will need ImageNet's ResNet-50 weights (this plan's "
                            f"probes used random ones): {error}")
    return warnings


def _tune(args: argparse.Namespace, plan: SweepPlan, storage: Path, report_dir: Path,
          tracking_uri: str, trainable: Any,
          campaign: CampaignContext | None = None) -> int:
    """Runs the sweep's trials on Tune, then prints its table, where its runs are and its
    report. ``campaign``: the campaign it belongs to. The terminal shows the sweep's first
    line (its estimated wall time), then a live line per trial when it changes; Tune's own
    output goes to ``driver.log`` in the sweep's Ray folder (``sweeps/live.py``), unless
    ``--verbose``."""
    if plan.search is not None:  # --search random|optuna: sweeps/search/tuner.py
        from sweeps.search.tuner import tune_search

        return tune_search(args, plan, storage, report_dir, tracking_uri, trainable)
    import ray
    from ray import tune
    from ray.tune.logger import CSVLoggerCallback, JsonLoggerCallback, TBXLoggerCallback

    from sweeps.executor import trial_resources
    from sweeps.live import LiveView, driver_log
    from sweeps.trainable import train_trial

    resources = trial_resources(args.cpus_per_trial, args.gpus_per_trial, args.eval_workers)
    needed = resources.required_resources
    available = ray.cluster_resources()
    short = {k: v for k, v in needed.items() if available.get(k, 0) < v}
    if short:
        raise PreforlError(
            f"one trial needs {needed} but the cluster has {available}; lower "
            f"--cpus-per-trial/--eval-workers/--gpus-per-trial or add nodes")
    trials, experiment, name = plan.trials, plan.experiment, plan.state_name
    callback = sweep_callback(args, plan, storage, report_dir, tracking_uri, campaign)
    runnable = tune.with_resources(trainable or train_trial, resources)
    # The classic trial table, whose columns can be chosen (Tune's newer one shows the spec
    # dict's tail and the first four metrics); Tune's loggers but TensorBoard's unless asked
    # for, which warns on every report about the non-scalar ``history``.
    os.environ["RAY_AIR_NEW_OUTPUT"] = "0"
    os.environ["TUNE_DISABLE_AUTO_CALLBACK_LOGGERS"] = "1"
    loggers: list[tune.Callback] = [CSVLoggerCallback(), JsonLoggerCallback()]
    if args.tensorboard:
        loggers.append(TBXLoggerCallback())
    reporter = tune.CLIReporter(metric_columns=TABLE_METRICS,
                                parameter_columns=table_parameters(trials))
    live = LiveView(trials, {t.key: t.config(plan.suite).steps for t in trials})
    print(start_line(plan, args, int(available.get("CPU", 1))), flush=True)
    log = None if args.verbose else storage / name / "driver.log"
    quiet: contextlib.AbstractContextManager[None] = contextlib.nullcontext()
    if log is not None:
        print(f"Tune's full output (its trial table, every result, errors' tracebacks): {log}",
              flush=True)
        # what the trials' processes print: a cluster's comes to the driver, a local Ray's
        # stays in its worker logs
        workers = "" if ray_address(args) else f"; the trials' own output is in {worker_logs()}"
        quiet = driver_log(log, f"\n=== {time.strftime('%Y-%m-%d %H:%M:%S')} driver "
                                f"{os.getpid()}: {' '.join(sys.argv)}{workers}\n")
    with quiet:
        def restored_tuner() -> tune.Tuner:
            put_trials_in_plan_order(storage / name, [t.key for t in trials])
            with callback.restoring():  # the restored callbacks log where this command says
                return tune.Tuner.restore(str(storage / name), runnable,
                                          resume_unfinished=True, resume_errored=True)

        resumed = args.resume and tune_state_saved(storage / name)
        if resumed:
            tuner = restored_tuner()
        else:  # a new sweep, or one whose driver was killed before Tune saved its state
            space = {"spec": tune.grid_search([t.as_dict() for t in trials]),
                     "cpus": args.cpus_per_trial, "eval_workers": args.eval_workers}
            tuner = tune.Tuner(
                runnable, param_space=space,
                tune_config=tune.TuneConfig(
                    trial_name_creator=lambda trial: trial.config["spec"]["key"],
                    trial_dirname_creator=lambda trial: trial.config["spec"]["key"],
                    # a trial's process runs the next trial of its resources: its start
                    # (torch, MuJoCo, Ray imports: about 9 s here) is paid once, not per trial
                    reuse_actors=True),
                run_config=tune.RunConfig(
                    name=name, storage_path=str(storage),
                    callbacks=[callback, live, *loggers], progress_reporter=reporter,
                    failure_config=tune.FailureConfig(max_failures=args.max_failures),
                    checkpoint_config=tune.CheckpointConfig(num_to_keep=2)))
        grid, restored = fit_through_memory_kills(tuner, restored_tuner, storage / name,
                                                  args.max_failures)
    results = [grid[i] for i in range(len(grid))]
    if resumed or restored:  # what a driver killed before lost, from Ray's storage
        callback.reconcile(results)
    by_key = {t.key: t for t in trials}
    rows: list[tuple[TrialSpec, dict[str, Any], Any]] = []
    for result in results:
        spec = (by_key.get(result.path.rstrip("/").rsplit("/", 1)[-1]) if result.config is None
                else TrialSpec(**result.config["spec"]))
        if spec is not None:
            rows.append((spec, result.metrics or {}, result.error))
    print("\n".join([format_table(rows), *table_notes(rows, plan.suite.name)]))
    print(f"\n{ui_lines(tracking_uri, [experiment])}\nRay results: {storage / name}"
          + ("" if log is None else f" (Tune's full output: {log})"))
    write_report(tracking_uri, [experiment], report_dir)
    return sweep_exit_code(storage / name,
                           [(spec.key, error) for spec, _, error in rows if error is not None])


if __name__ == "__main__":
    sys.exit(main())
