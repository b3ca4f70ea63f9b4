"""Command line: ``python -m preforl train|collect|evaluate|suites``.

Bad input exits with status 2 and one line that names the problem and the fix.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import cast

from preforl.algorithms import ALGORITHMS, get_algorithm, hyperparameters
from preforl.catalog import PROFILES, SUITES
from preforl.config import at_least, field_help, parse_assignments
from preforl.errors import ConfigError, PreforlError
from preforl.suites import get_suite

__all__ = ["main"]


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    try:
        args = _parser(_algo_help(argv)).parse_args(argv)
        return cast(int, args.command(args))
    except PreforlError as error:
        print(f"error: {error}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted; run the same command again to resume from the last checkpoint",
              file=sys.stderr)
        return 130


def _train(args: argparse.Namespace) -> int:
    from preforl.run import set_threads, train_run

    suite = get_suite(args.suite)
    suite.check_task(args.task)
    assignments = parse_assignments(args.set)
    for name in ("algo", "seed"):
        if name in assignments:
            raise ConfigError(f"{name} is set by --{name}, not --set")
    config = suite.config(args.profile, algo=args.algo, seed=args.seed, **assignments)
    out = args.out or Path("runs") / "train" / suite.name / args.task / f"{args.algo}-seed{args.seed}"
    set_threads(args.threads)
    result = train_run(suite, args.task, config, out, device=args.device,
                       progress=not args.no_progress)
    rule = {"success_rule": result["success_rule"]} if result["success_rule"] else {}
    print(json.dumps({"out": str(out), **rule, "eval": result["eval"]}))
    return 0


def _collect(args: argparse.Namespace) -> int:
    suite = get_suite(args.suite)
    suite.check_task(args.task)
    if suite.collect is None:
        raise PreforlError(f"suite {suite.name} uses published datasets; nothing to collect")
    sizes = {} if args.episodes is None else {"episodes": args.episodes}
    collect = suite.for_obs(args.obs).collect
    assert collect is not None  # a suite's image variant collects where the suite does
    dataset_id = collect(args.task, seed=args.seed, **sizes)
    print(dataset_id)
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from preforl.run import evaluate_saved_run

    print(json.dumps(evaluate_saved_run(args.run, episodes=args.episodes, device=args.device)))
    return 0


def _suites(args: argparse.Namespace) -> int:
    for suite in SUITES.values():
        if suite.dataset_tasks:
            print(f"{suite.name} any: the id of a Minari dataset on this machine (`minari list "
                  f"local`; MINARI_DATASETS_PATH)")
        else:
            print(f"{suite.name} {len(suite.tasks)} {' '.join(suite.tasks)}")
    return 0


def _algo_help(argv: list[str]) -> str:
    """The ``train --help`` lines of the own hyperparameters of the command line's ``--algo``,
    read before the parser that documents them is built (a bad reference fails here)."""
    algo = _given_algo(argv) if argv[:1] == ["train"] else None
    if algo is None:
        return ("an algorithm's own hyperparameters (Algorithm.Hyperparameters) are --set "
                "names too:\n  train --algo NAME --help lists them")
    own = hyperparameters(get_algorithm(algo))
    if not own:
        return f"--algo {algo} has no hyperparameters of its own"
    return f"hyperparameters of --algo {algo}, for --set:\n" + "\n".join(
        f"  {f.name:<17}{f.metadata.get('help', '')} ({type(f.default).__name__}, default "
        f"{f.default})" for f in own)


def _given_algo(argv: list[str]) -> str | None:
    for i, arg in enumerate(argv):
        if arg.startswith("--algo="):
            return arg.partition("=")[2]
        if arg == "--algo" and i + 1 < len(argv):
            return argv[i + 1]
    return None


def _parser(algo_help: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m preforl", description=__doc__)
    commands = parser.add_subparsers(required=True, metavar="COMMAND")

    train = commands.add_parser("train", help="train, evaluate and write DIR/result.json",
                                formatter_class=argparse.RawDescriptionHelpFormatter,
                                epilog="hyperparameters for --set:\n" + "\n".join(
                                    f"  {name:<17}{text}" for name, text in field_help().items())
                                + f"\n\n{algo_help}")
    train.add_argument("--suite", required=True, help=f"one of {', '.join(SUITES)}")
    train.add_argument("--task", required=True, help="a task of the suite (see `suites`)")
    train.add_argument("--algo", default="preforl",
                       help=f"{' | '.join(ALGORITHMS)}, an installed algorithm's name (entry "
                            f"points of group preforl.algorithms) or MODULE:CLASS, e.g. "
                            f"my_pkg.my_module:MyAlgo (its folder on PYTHONPATH)")
    train.add_argument("--seed", type=at_least(0), default=0)
    train.add_argument("--profile", default="paper", choices=PROFILES)
    train.add_argument("--set", action="extend", nargs="+", default=[], metavar="NAME=VALUE",
                       help="override hyperparameters: NAME=VALUE ... (repeatable)")
    train.add_argument("--out", help="run directory (default runs/train/SUITE/TASK/ALGO-seedN); "
                                     "an unfinished run there is resumed")
    train.add_argument("--device", default="auto", help="auto | cpu | cuda")
    train.add_argument("--threads", type=at_least(1),
                       help="torch threads (default: torch's choice)")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    train.set_defaults(command=_train)

    collect = commands.add_parser("collect", help="generate and cache a suite's dataset")
    collect.add_argument("--suite", required=True)
    collect.add_argument("--task", required=True)
    collect.add_argument("--episodes", type=at_least(1),
                         help="episodes (metaworld, default 50) or goals (maze2d, default 1000)")
    collect.add_argument("--seed", type=at_least(0), default=0, help="first demonstration seed")
    collect.add_argument("--obs", default="state", choices=("state", "image"),
                         help="image: also render 84x84 RGB frames (metaworld; slow on a "
                              "CPU, see docs/benchmarks.md)")
    collect.set_defaults(command=_collect)

    evaluate = commands.add_parser("evaluate", help="evaluate a finished run's checkpoint")
    evaluate.add_argument("--run", required=True, help="the run directory of `train`")
    evaluate.add_argument("--episodes", type=at_least(1), help="default: the run's eval_episodes")
    evaluate.add_argument("--device", default="auto", help="where the policy runs: auto | cpu | cuda")
    evaluate.set_defaults(command=_evaluate)

    suites = commands.add_parser("suites", help="list suites and their tasks")
    suites.set_defaults(command=_suites)
    return parser


if __name__ == "__main__":
    sys.exit(main())
