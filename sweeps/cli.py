"""The command line of ``python sweeps/run.py``: its options, and the parser a campaign's sweeps
are read with (a bad option raises, naming it, instead of exiting)."""

from __future__ import annotations

import argparse
from typing import NoReturn

from preforl.catalog import PROFILES, SUITES
from preforl.config import at_least
from preforl.errors import ConfigError
from sweeps.search.plan import add_search_arguments
from sweeps.space import ABLATIONS
from tracking.mlflow_logger import DEFAULT_TRACKING_URI

__all__ = ["campaign_parser", "parser"]


def _gpus(text: str) -> float:
    """GPUs per trial: a fraction of one GPU, or whole GPUs (what Ray can place)."""
    value = at_least(0, float)(text)
    if value > 1 and not value.is_integer():
        raise argparse.ArgumentTypeError(f"must be at most 1 or a whole number, got {text}")
    return value


class _CampaignParser(argparse.ArgumentParser):
    """Parses a campaign sweep's options: a bad one raises, naming it, instead of exiting."""

    def error(self, message: str) -> NoReturn:
        raise ConfigError(message)


def campaign_parser() -> argparse.ArgumentParser:
    return parser(_CampaignParser)


def parser(kind: type[argparse.ArgumentParser] = argparse.ArgumentParser
           ) -> argparse.ArgumentParser:
    p = kind(prog="python sweeps/run.py", description="The sweep service: the paper's grids, "
             "searches and campaigns on Ray Tune, logged to MLflow.")
    p.add_argument("--suite", choices=list(SUITES), help="the suite to sweep")
    p.add_argument("--campaign", help="run a campaign instead: NAME of sweeps/campaigns/NAME.toml "
                                      "(paper, cpu) or a .toml path; --resume continues it")
    p.add_argument("--only", help="with --campaign: run only these of its sweeps "
                                  "(comma-separated names, run in the file's order); the rest "
                                  "are left for a later --resume")
    p.add_argument("--dry-run", action="store_true",
                   help="print the trials, their count and an estimated wall time; run nothing")
    p.add_argument("--tasks", help="comma-separated tasks (default: all; quick: a few)")
    p.add_argument("--algos", help="comma-separated of preforl,bc,cpl, installed algorithms' "
                                   "entry-point names and MODULE:CLASS paths (default: "
                                   "preforl,bc; preforl for ablations); on a cluster, an "
                                   "algorithm's package must be installed on every node")
    p.add_argument("--ablation", default="none", choices=ABLATIONS,
                   help="the paper's grid to sweep (none = the suite's main table)")
    p.add_argument("--seeds", type=int, help="seeds per setting (default: paper 5, quick 2)")
    p.add_argument("--profile", default="paper", choices=PROFILES)
    p.add_argument("--set", action="extend", nargs="+", default=[], metavar="NAME=VALUE",
                   help="fix hyperparameters for every trial: NAME=VALUE ... (repeatable)")
    p.add_argument("--grid", action="extend", nargs="+", default=[], metavar="NAME=V1,V2",
                   help="sweep hyperparameters: NAME=V1,V2 ... (repeatable), crossed with the rest")
    p.add_argument("--eval-episodes", type=at_least(1), help="evaluation episodes per evaluation")
    p.add_argument("--num-cpus", type=at_least(1), help="CPUs of the local Ray (default: all)")
    p.add_argument("--cpus-per-trial", type=at_least(1), default=1,
                   help="CPUs of a trial's training")
    p.add_argument("--eval-workers", type=at_least(0), default=0,
                   help="Ray tasks (1 CPU each) that evaluate beside the trial's own process "
                        "(default 0: the trial plays every episode, the policy on its GPU if it "
                        "has one; the fastest layout when trials outnumber CPUs)")
    p.add_argument("--gpus-per-trial", type=_gpus, default=0.0, help="GPUs per trial (0.5 ok)")
    p.add_argument("--max-failures", type=at_least(0), default=2,
                   help="retries of a failing trial")
    p.add_argument("--address", help="Ray cluster: auto or HOST:PORT (default: RAY_ADDRESS, "
                                     "else a local Ray)")
    p.add_argument("--tracking-uri", help=f"MLflow URI (default: {DEFAULT_TRACKING_URI})")
    p.add_argument("--experiment", help="sweep and MLflow experiment name "
                                        "(default: SUITE-ABLATION-PROFILE)")
    p.add_argument("--storage", help="Ray Tune storage (default: runs/ray)")
    p.add_argument("--report-dir", help="where the sweep's report goes (default: "
                                        "STORAGE/../reports/EXPERIMENT)")
    p.add_argument("--resume", action="store_true", help="continue an interrupted sweep")
    p.add_argument("--until-decided", action="store_true",
                   help="after the sweep's seeds, add seeds in rounds to the compared settings "
                        "whose claim verdict is still open, until decided or --max-seeds "
                        "(a group-sequential rule: tracking/inference/sequential.py)")
    p.add_argument("--max-seeds", type=at_least(2), default=10,
                   help="with --until-decided: the most seeds a setting gets (default 10)")
    add_search_arguments(p)  # --search, --space, --num-samples, ...: sweeps/search/plan.py
    p.add_argument("--tensorboard", action="store_true",
                   help="also write TensorBoard event files in each trial's folder")
    p.add_argument("--verbose", action="store_true",
                   help="Tune's own output on the terminal (its trial table, every result) "
                        "instead of a line per trial when it changes; without it, that output "
                        "goes to STORAGE/EXPERIMENT/driver.log")
    return p
