"""The run configuration: one frozen dataclass, one documented field per hyperparameter.

Field names are the public hyperparameter names, used the same in ``--set name=value``, Ray
search spaces and MLflow params. The paper's per-suite values live in ``preforl.suites``. An
algorithm may declare hyperparameters of its own (``Algorithm.Hyperparameters``): their values
are ``algo_params``, and their names are used like the fields' (``from_values``, ``to_params``).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
from collections.abc import Callable, Iterable, Mapping
from dataclasses import dataclass, field
from typing import Any

from preforl.data.seeds import SEED_BLOCK
from preforl.degrade_checks import margin_check, n_neighbors_check, nprobe_check, sigma_check
from preforl.errors import ConfigError

__all__ = ["DATASET_SEED_WORD", "ENCODERS", "OBSERVATIONS", "OPERATORS", "POLICIES", "PRECISIONS",
           "TrainConfig", "at_least", "field_help", "field_names", "parse_assignments",
           "parse_value"]

OPERATORS = ("action", "state", "action+state")
POLICIES = ("fixed_var", "gaussian")
PRECISIONS = ("fp32", "bf16", "auto")
OBSERVATIONS = ("state", "image")
ENCODERS = ("conv", "resnet50")
DATASET_SEED_WORD = "seed"  # dataset_seed=seed: each training seed's own dataset


def _doc(text: str, default: Any) -> Any:
    return field(default=default, metadata={"help": text})


@dataclass(frozen=True)
class TrainConfig:
    algo: str = _doc("preforl | bc | cpl (cpl contrasts D+ with D- segments), an installed "
                     "algorithm's entry-point name, or MODULE:CLASS (see preforl.algorithms)",
                     "preforl")
    sigma: float = _doc("action noise std as a fraction of the action range (0.01 = 1%)", 0.01)
    lam: float = _doc("contrastive bias λ in (0, 1] that down-weights negatives (eq. 3)", 0.5)
    k: int = _doc("representative segment length", 100)
    window: int = _doc("contiguous window the k indices are drawn from (min(window, T))", 200)
    ratio: float = _doc("degraded copies of D+ made once per operator (1, 5, 10) or inf = "
                        "fresh negatives every batch", math.inf)
    alpha: float = _doc("temperature α of A = α log π (eq. 2)", 0.1)
    gamma: float = _doc("discount γ inside a segment", 1.0)
    batch_size: int = _doc("preferred segments per gradient step (algo=bc with k=1, window=1: "
                           "a conventional transition-batch BC, batch_size transitions a step)",
                           64)
    steps: int = _doc("gradient steps", 15000)
    lr: float = _doc("Adam learning rate", 3e-4)
    hidden: tuple[int, ...] = _doc("MLP hidden sizes, e.g. 1024,1024,1024", (1024, 1024, 1024))
    operators: str = _doc("degradation operators: action | state | action+state", "action")
    policy: str = _doc("fixed_var (log π = -|μ(s) - a|², CPL's form) | gaussian (learned std)",
                       "fixed_var")
    obs: str = _doc("what the policy sees: state (the env's vector) | image (84x84 RGB renders)",
                    "state")
    encoder: str = _doc("obs=image: conv (small CNN, the CPU default) | resnet50 (Table 11)", "conv")
    pretrained: bool = _doc("encoder=resnet50: start from the ImageNet weights (false = random "
                            "init, an explicit opt-in)", True)
    encoder_chunk: int = _doc("obs=image: frames per encoder pass in training (0 = the whole "
                              "batch in one pass); fewer bound the encoder's memory, with "
                              "batch-norm statistics per chunk (see preforl.trainer)", 0)
    bc_coeff: float = _doc("weight of an added BC term (CPL's cpl_bc variant; 0 = off)", 0.0)
    bc_steps: int = _doc("gradient steps of BC alone before the contrastive loss (CPL's BC "
                         "pretraining; 0 = off; counted within `steps`; algo=bc: ignored, "
                         "BC throughout)", 0)
    n_neighbors: int = _doc("neighbours searched by the state degrader", 10)
    nprobe: int = _doc("IVF lists probed by the state degrader", 10)
    margin: float = _doc("state degrader: neighbour score must be <= s - margin·|s|", 0.1)
    seed: int = _doc("training seed (evaluation seeds are derived, disjoint from the data's)", 0)
    dataset_seed: int | str = _doc("generated suites (metaworld, maze2d): the base seed of the "
                                   "demonstration set; `seed` = the training seed's own (a new "
                                   "dataset per seed, so the spread over seeds includes the "
                                   "data's)", 0)
    eval_episodes: int = _doc("evaluation episodes per evaluation", 50)
    eval_every: int = _doc("gradient steps between evaluations (0 = only at the end)", 0)
    log_every: int = _doc("gradient steps between train-metric logs", 100)
    checkpoint_every: int = _doc("gradient steps between checkpoints (0 = only at the end)", 1000)
    precision: str = _doc("fp32 | bf16 (autocast; loss and log-probs stay fp32) | auto (bf16 "
                          "where the device has bf16 matmul kernels, else fp32)", "fp32")
    # The algorithm's own hyperparameters: an instance of its ``Hyperparameters`` (None where
    # it declares none), its defaults unless given. Not a --set name itself: its fields are.
    algo_params: Any = None
    success_return: float | None = _doc(
        "suite minari: D+ = episodes whose return is above this (the dataset's success infos "
        "are then not used); unset (nan) = its infos[\"success\"|\"is_success\"], else its "
        "75th-percentile return", None)
    eval_env: str = _doc("suite minari: the registered gymnasium id to evaluate in (\"\" = the "
                         "environment the dataset records)", "")

    def __post_init__(self) -> None:
        checks = [
            sigma_check(self.sigma),
            (0 < self.lam <= 1, f"lam must be in (0, 1], got {self.lam}"),
            (self.k >= 1, f"k must be >= 1, got {self.k}"),
            (self.window >= self.k, f"window must be >= k (k={self.k}), got {self.window}"),
            (self.ratio == math.inf or (self.ratio >= 1 and float(self.ratio).is_integer()),
             f"ratio must be a positive integer or inf, got {self.ratio}"),
            (self.alpha > 0, f"alpha must be > 0, got {self.alpha}"),
            (0 < self.gamma <= 1, f"gamma must be in (0, 1], got {self.gamma}"),
            (self.batch_size >= 1, f"batch_size must be >= 1, got {self.batch_size}"),
            (self.steps >= 0, f"steps must be >= 0, got {self.steps}"),
            (self.lr > 0, f"lr must be > 0, got {self.lr}"),
            (len(self.hidden) >= 1 and all(h >= 1 for h in self.hidden),
             f"hidden must list positive layer sizes, e.g. 256,256, got {self.hidden}"),
            (self.operators in OPERATORS,
             f"operators must be one of {', '.join(OPERATORS)}, got {self.operators!r}"),
            (self.policy in POLICIES,
             f"policy must be one of {', '.join(POLICIES)}, got {self.policy!r}"),
            (self.obs in OBSERVATIONS,
             f"obs must be one of {', '.join(OBSERVATIONS)}, got {self.obs!r}"),
            (self.encoder in ENCODERS,
             f"encoder must be one of {', '.join(ENCODERS)}, got {self.encoder!r}"),
            (isinstance(self.pretrained, bool),
             f"pretrained must be true or false, got {self.pretrained!r}"),
            (self.encoder_chunk >= 0,
             f"encoder_chunk must be >= 0 (0 = no chunks), got {self.encoder_chunk}"),
            (self.bc_coeff >= 0, f"bc_coeff must be >= 0, got {self.bc_coeff}"),
            (0 <= self.bc_steps <= self.steps,
             f"bc_steps must be in [0, steps] (steps={self.steps}), got {self.bc_steps}"),
            n_neighbors_check(self.n_neighbors),
            nprobe_check(self.nprobe),
            margin_check(self.margin),
            (0 <= self.eval_episodes <= SEED_BLOCK,
             f"eval_episodes must be in [0, {SEED_BLOCK}], got {self.eval_episodes}"),
            (self.seed >= 0, f"seed must be >= 0, got {self.seed}"),
            (self.dataset_seed == DATASET_SEED_WORD or (type(self.dataset_seed) is int
                                                        and self.dataset_seed >= 0),
             f"dataset_seed must be an integer >= 0 or the word {DATASET_SEED_WORD!r} (the "
             f"training seed's own dataset), got {self.dataset_seed!r}"),
            (self.eval_every >= 0, f"eval_every must be >= 0, got {self.eval_every}"),
            (self.log_every >= 1, f"log_every must be >= 1, got {self.log_every}"),
            (self.checkpoint_every >= 0,
             f"checkpoint_every must be >= 0, got {self.checkpoint_every}"),
            (self.precision in PRECISIONS,
             f"precision must be one of {', '.join(PRECISIONS)}, got {self.precision!r}"),
            (self.success_return is None or math.isfinite(self.success_return),
             f"success_return must be a finite number (nan: unset), got {self.success_return}"),
        ]
        for ok, message in checks:
            if not ok:
                raise ConfigError(message)
        # The registry's algorithms are typed against this module, so it is read here.
        from preforl.algorithms import get_algorithm

        declared = get_algorithm(self.algo).Hyperparameters
        if declared is None:
            if self.algo_params is not None:
                raise ConfigError(f"algo {self.algo} declares no hyperparameters of its own, "
                                  f"got algo_params={self.algo_params!r}")
        elif self.algo_params is None:  # TrainConfig(algo=...): the algorithm's defaults
            object.__setattr__(self, "algo_params", declared())  # frozen: set once, here
        elif not isinstance(self.algo_params, declared):
            raise ConfigError(f"algo_params of algo {self.algo} must be its Hyperparameters, got "
                              f"{self.algo_params!r}; build the config with from_values")

    @property
    def data_seed(self) -> int:
        """The base seed of the generated dataset this run trains on (``dataset_seed``
        resolved)."""
        return self.seed if self.dataset_seed == DATASET_SEED_WORD else int(self.dataset_seed)

    @property
    def operator_list(self) -> tuple[str, ...]:
        return tuple(self.operators.split("+"))

    def replace(self, **changes: Any) -> TrainConfig:
        return dataclasses.replace(self, **changes)

    def to_params(self) -> dict[str, Any]:
        """Flat, printable values (hidden as '1024,1024', ratio inf as 'inf') for trackers; the
        algorithm's own hyperparameters beside the fields, under their own names."""
        params = dataclasses.asdict(self)
        params.update(params.pop("algo_params") or {})
        params["hidden"] = ",".join(str(h) for h in self.hidden)
        params["ratio"] = "inf" if self.ratio == math.inf else int(self.ratio)
        return params

    @classmethod
    def from_values(cls, values: Mapping[str, Any]) -> TrainConfig:
        """Builds a config from typed or string values (as from ``--set`` or ``to_params``),
        the algorithm's own hyperparameters among them (parsed to their defaults' types)."""
        from preforl.algorithms import get_algorithm, hyperparameters

        algo = str(values.get("algo", _defaults()["algo"]))
        algorithm = get_algorithm(algo)
        own = {f.name: f.default for f in hyperparameters(algorithm)}
        unknown = sorted(set(values) - set(field_names()) - set(own))
        if unknown:
            raise ConfigError(
                f"unknown hyperparameter {', '.join(unknown)}; valid names: "
                f"{', '.join(field_names() + list(own))}"
            )
        mine = {name: parse_value(name, value) for name, value in values.items() if name not in own}
        if algorithm.Hyperparameters is None:
            return cls(**mine)
        try:
            algo_params = algorithm.Hyperparameters(**{
                name: parse_value(name, value, default=own[name])
                for name, value in values.items() if name in own})
        except ConfigError:
            raise
        except (TypeError, ValueError) as error:  # its checks, raising other than ConfigError
            raise ConfigError(f"algo {algo}: {error}") from None
        return cls(**mine, algo_params=algo_params)


def field_names() -> list[str]:
    """The ``--set`` names of ``TrainConfig`` (an algorithm may add its own: ``from_values``)."""
    return list(field_help())


def field_help() -> dict[str, str]:
    return {f.name: f.metadata["help"] for f in dataclasses.fields(TrainConfig)
            if f.name != "algo_params"}


def _defaults() -> dict[str, Any]:
    return {f.name: f.default for f in dataclasses.fields(TrainConfig)}


def parse_value(name: str, value: Any, *, default: Any = dataclasses.MISSING) -> Any:
    """Converts a string (or an already typed value) to the type of ``default``, by default
    the field ``name``'s. A name TrainConfig lacks is left as given: an algorithm's own
    hyperparameter, which ``from_values`` parses once it knows the algorithm."""
    if default is dataclasses.MISSING:
        if name not in _defaults():
            return value
        default = _defaults()[name]
    if not isinstance(value, str):
        return tuple(int(h) for h in value) if name == "hidden" else value
    try:
        if name == "hidden":
            return tuple(int(h) for h in value.split(",") if h.strip())
        if name == "ratio":
            return math.inf if value.strip().lower() in ("inf", "infinity") else float(value)
        if name == "dataset_seed":  # an integer or a word: __post_init__ says which words
            text = value.strip()
            return int(text) if text.lstrip("-").isdigit() else text
        if name == "success_return":  # a number, or unset
            text = value.strip().lower()
            return None if text in ("", "nan", "none") else float(text)
        if isinstance(default, bool):
            flag = value.strip().lower()
            if flag not in ("1", "true", "yes", "0", "false", "no"):
                raise ValueError(value)
            return flag in ("1", "true", "yes")
        if isinstance(default, int):
            return int(value)
        if isinstance(default, float):
            return float(value)
    except ValueError:
        kind = "number" if name == "success_return" else type(default).__name__
        raise ConfigError(f"{name}={value!r} is not a valid {kind}") from None
    return value


def at_least(minimum: float, kind: type = int) -> Callable[[str], Any]:
    """An argparse type for a command-line count: a ``kind`` number >= ``minimum``."""
    def parse(text: str) -> Any:
        try:
            value = kind(text)
        except ValueError:
            noun = "a whole number" if kind is int else "a number"
            raise argparse.ArgumentTypeError(f"must be {noun}, got {text!r}") from None
        if value < minimum:
            raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {text}")
        return value
    parse.__name__ = kind.__name__
    return parse


def parse_assignments(assignments: Iterable[str]) -> dict[str, str]:
    """Parses ``name=value`` strings (``--set``) into a dict; ``from_values`` checks the names."""
    values: dict[str, str] = {}
    for item in assignments:
        name, sep, value = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--set expects name=value, got {item!r}")
        values[name.strip()] = value.strip()
    return values
