"""How a search trial should cover its seeds: S seeds trained in turn (S real ``Trainer``
steps, one after the other) against S seeds trained together as one vectorised model (each
seed's own pair batch, one ``torch.func.vmap`` forward/backward over the S stacked policies,
one fused Adam step over the stacked parameters: the same arithmetic as S separate steps).

    python benchmarks/seeds.py                               # quick and paper sizes, 3 seeds
    python benchmarks/seeds.py --seeds 3 --size quick --device cuda --json

Prints seed-steps per second (one seed advancing one gradient step) for both ways and their
ratio (medians over rounds that time both ways in turn), at MetaWorld's quick size (hidden
256x3, bf16) and paper size (1024x3, fp32), batch 64, k 100, on a synthetic dataset of
MetaWorld's shape (39-d states, 4-d actions). Pair sampling stays per seed in both ways (each
seed has its own sampler and RNG streams); only the policy's pass and the optimizer step are
batched. Also prints the 1-minute load average: on a shared machine the numbers are only
comparable within one run.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import sys
import time
from pathlib import Path
from typing import Any

import torch
from torch import nn
from torch.func import functional_call, grad_and_value, stack_module_state, vmap

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from preforl.config import TrainConfig  # noqa: E402
from preforl.data.synthetic import synthetic_dataset  # noqa: E402
from preforl.pairs import PairBatch  # noqa: E402
from preforl.trainer import Trainer, resolve_device  # noqa: E402

SIZES: dict[str, dict[str, Any]] = {  # MetaWorld's profiles (preforl/catalog.py): hidden and precision differ
    "quick": dict(hidden=(256, 256, 256), precision="bf16"),
    "paper": dict(hidden=(1024, 1024, 1024), precision="fp32"),
}


class _LossOf(nn.Module):
    """``Trainer.loss`` as a module whose only parameters are the policy's, so that
    ``functional_call`` can run it on one seed's slice of the stacked parameters."""

    def __init__(self, trainer: Trainer) -> None:
        super().__init__()
        self.policy = trainer.policy
        self.trainer = trainer

    def forward(self, states: torch.Tensor, actions: torch.Tensor, mask: torch.Tensor,
                neg_actions: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        return self.trainer.loss(PairBatch(states, actions, mask, neg_actions))


class Vectorised:
    """S trainers' policies stacked and stepped as one model."""

    def __init__(self, trainers: list[Trainer]) -> None:
        self.trainers = trainers
        params, self.buffers = stack_module_state([t.policy for t in trainers])
        self.params = {name: p.detach().requires_grad_() for name, p in params.items()}
        self.optimizer = torch.optim.Adam(list(self.params.values()),
                                          lr=trainers[0].config.lr, fused=True)
        loss_of = _LossOf(trainers[0])

        def loss(params: dict[str, torch.Tensor], buffers: dict[str, torch.Tensor],
                 *batch: torch.Tensor) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
            named = {f"policy.{k}": v for k, v in {**params, **buffers}.items()}
            return functional_call(loss_of, named, batch)

        self.step_fn = vmap(grad_and_value(loss, has_aux=True))

    def train_step(self) -> torch.Tensor:
        batches = [t.sampler.sample(t.generator, t.noise) for t in self.trainers]
        stacked = [torch.stack([getattr(b, name) for b in batches])
                   for name in ("states", "actions", "mask", "neg_actions")]
        grads, (loss, _) = self.step_fn(self.params, self.buffers, *stacked)
        for name, param in self.params.items():
            param.grad = grads[name]
        self.optimizer.step()
        self.optimizer.zero_grad(set_to_none=True)
        return loss


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def _rate(step: Any, device: torch.device, seconds: float, warmup: int = 3) -> float:
    for _ in range(warmup):
        step()
    _sync(device)
    count, start = 0, time.perf_counter()
    while count < 3 or time.perf_counter() - start < seconds:
        step()
        count += 1
    _sync(device)
    return count / (time.perf_counter() - start)


def bench(size: str, seeds: int, seconds: float, device: str, rounds: int = 3
          ) -> dict[str, Any]:
    dataset = synthetic_dataset(39, 4, 50, 0)
    config = TrainConfig(batch_size=64, k=100, window=200, eval_episodes=0, **SIZES[size])
    trainers = [Trainer.create(config.replace(seed=s), dataset, device=device)
                for s in range(seeds)]
    dev = trainers[0].device
    load_before = os.getloadavg()[0]
    vectorised = Vectorised(trainers)
    in_turn, together = [], []
    for _ in range(rounds):  # alternated, so that a change in the machine's load hits both
        in_turn.append(_rate(lambda: [t.train_step() for t in trainers], dev, seconds) * seeds)
        together.append(_rate(vectorised.train_step, dev, seconds) * seeds)
    ratios = [b / a for a, b in zip(in_turn, together, strict=True)]
    return {"size": size, "seeds": seeds, "device": str(dev), "threads": torch.get_num_threads(),
            "hidden": list(config.hidden), "precision": config.precision,
            "batch_size": config.batch_size, "k": config.k, "rounds": rounds,
            "in_turn_seed_steps_per_s": statistics.median(in_turn),
            "together_seed_steps_per_s": statistics.median(together),
            "speedup": statistics.median(ratios), "speedups": ratios,
            "load_average": [load_before, os.getloadavg()[0]], "cpus": os.cpu_count()}


def main() -> None:
    parser = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    parser.add_argument("--seeds", type=int, default=3)
    parser.add_argument("--size", choices=(*SIZES, "both"), default="both")
    parser.add_argument("--seconds", type=float, default=10.0,
                        help="timed seconds per way and round")
    parser.add_argument("--rounds", type=int, default=3,
                        help="rounds, each timing both ways; medians are printed")
    parser.add_argument("--threads", type=int, default=2, help="torch threads (a trial's CPUs)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    parser.add_argument("--json", action="store_true", help="one JSON list on the last line")
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    device = str(resolve_device(args.device))
    results = []
    for size in SIZES if args.size == "both" else (args.size,):
        result = bench(size, args.seeds, args.seconds, device, args.rounds)
        results.append(result)
        print(f"{size:>5} ({result['precision']}, {result['device']}, {result['threads']} "
              f"threads): {args.seeds} seeds in turn {result['in_turn_seed_steps_per_s']:.3g} "
              f"seed-steps/s, together {result['together_seed_steps_per_s']:.3g} seed-steps/s "
              f"(x{result['speedup']:.2f}; rounds "
              f"{', '.join(f'{r:.2f}' for r in result['speedups'])}); load average "
              f"{result['load_average'][0]:.1f} -> "
              f"{result['load_average'][1]:.1f} on {result['cpus']} CPUs", flush=True)
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
