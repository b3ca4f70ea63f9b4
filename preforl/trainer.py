"""One training run: config + dataset -> fitted policy, metrics and checkpoints.

The loop of Algorithm 1: sample pairs, one policy pass, the algorithm's loss (``preforl.algorithms``:
PREFORL, CPL, BC; the BC loss alone in the first ``bc_steps``, CPL's BC pretraining), one Adam
step. The trainer knows nothing of Ray or MLflow: it writes to a ``Logger`` and calls an
optional ``evaluate(policy) -> metrics``.

A checkpoint holds the policy, the optimizer, the step and every RNG state, so a run stopped
at step N and resumed reproduces the uninterrupted run exactly (bit for bit on CPU in fp32).
"""

from __future__ import annotations

import os
import pickle
from collections.abc import Callable
from contextlib import nullcontext
from pathlib import Path
from typing import Any

import torch
from tqdm import tqdm

from preforl.algorithms import Algorithm, StepTerms, get_algorithm
from preforl.config import TrainConfig
from preforl.data.trajectories import TrajectoryDataset
from preforl.errors import ConfigError, PreforlError
from preforl.inference import resolve_precision
from preforl.logger import Logger, NullLogger
from preforl.loss import pair_logits
from preforl.pairs import PairBatch, PairSampler
from preforl.policy import MLPPolicy, build_policy, log_prob
from preforl.seeding import rng_state, seed_everything, set_rng_state

__all__ = ["CHECKPOINT_NAME", "Evaluate", "Trainer", "read_checkpoint", "resolve_device"]

Evaluate = Callable[[MLPPolicy], dict[str, float]]
CHECKPOINT_NAME = "checkpoint.pt"  # a run directory's (and a Tune checkpoint's) checkpoint file
# Fields a resumed run may change: they say how long and how often, not what is learned.
SCHEDULE_FIELDS = ("steps", "eval_every", "eval_episodes", "log_every", "checkpoint_every")


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``auto``: a GPU if torch sees one, else the CPU; a named device must exist here."""
    if str(device) == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError:
        resolved = None
    if resolved is None or resolved.type not in ("cpu", "cuda"):
        raise ConfigError(f"--device {device}: not a device this tool runs on; use auto, cpu, "
                          f"cuda or cuda:N")
    gpus = torch.cuda.device_count() if torch.cuda.is_available() else 0
    if resolved.type == "cuda" and not gpus:
        raise ConfigError(f"--device {device}: torch sees no CUDA GPU on this machine (torch "
                          f"{torch.__version__}); use --device cpu, or auto to take a GPU "
                          f"only where there is one")
    if resolved.type == "cuda" and (resolved.index or 0) >= gpus:
        raise ConfigError(f"--device {device}: torch sees {gpus} CUDA GPU(s), cuda:0 to "
                          f"cuda:{gpus - 1}")
    return resolved


class Trainer:
    """Fits ``policy`` with ``optimizer`` on the pairs ``sampler`` draws, minimising
    ``algorithm``'s loss. ``Trainer.create`` builds all four from a config."""

    def __init__(
        self,
        config: TrainConfig,
        sampler: PairSampler,
        policy: MLPPolicy,
        optimizer: torch.optim.Optimizer,
        algorithm: Algorithm,
        *,
        logger: Logger | None = None,
    ) -> None:
        self.config = config
        self.sampler = sampler
        self.policy = policy
        self.optimizer = optimizer
        self.algorithm = algorithm
        self.logger = logger or NullLogger()
        self.device = sampler.device
        self.generator = torch.Generator().manual_seed(config.seed)
        self.noise = torch.Generator(device=self.device).manual_seed(config.seed + 1)
        self.step = 0

    @classmethod
    def create(cls, config: TrainConfig, dataset: TrajectoryDataset, *,
               logger: Logger | None = None, device: str | torch.device = "auto") -> Trainer:
        """The run ``config`` describes, seeded: its algorithm, pair sampler, policy and
        optimizer, on ``device`` (auto: a GPU if torch sees one). ``precision=auto`` becomes
        the device's (``Trainer.config`` holds what it trains with)."""
        device = resolve_device(device)
        config = config.replace(precision=resolve_precision(config.precision, device))
        seed_everything(config.seed)
        algorithm = get_algorithm(config.algo)
        # First: it checks that the data suits the config (e.g. frames for obs=image).
        sampler = PairSampler(dataset, config, algorithm, device=device,
                              setup_seed=config.seed + 1_000_003)
        policy = build_policy(config, dataset).to(device)
        # fused: one kernel for the whole update (on CPU too), instead of ~10 passes per tensor
        optimizer = torch.optim.Adam(policy.parameters(), lr=config.lr, fused=True)
        return cls(config, sampler, policy, optimizer, algorithm, logger=logger)

    # -- one gradient step ------------------------------------------------------------------
    def train_step(self) -> dict[str, torch.Tensor]:
        """Samples a batch, takes one optimizer step, returns detached train metrics."""
        batch = self.sampler.sample(self.generator, self.noise)
        if 0 < self.config.bc_steps == self.step:  # the contrastive loss's first step
            self.optimizer.state.clear()  # a fresh Adam, as CPL's code starts one here
        self.optimizer.zero_grad(set_to_none=True)
        chunk = self.config.encoder_chunk
        frames = batch.policy_inputs if self.policy.encoder is not None and chunk else None
        if frames is not None and chunk < frames.shape[:-3].numel():
            metrics = self._chunked_backward(batch, frames, chunk)
        else:
            loss, metrics = self.loss(batch)
            loss.backward()
        self.optimizer.step()
        self.step += 1
        return metrics

    def _chunked_backward(self, batch: PairBatch, frames: torch.Tensor, chunk: int
                          ) -> dict[str, torch.Tensor]:
        """The loss's gradients, the encoder run on ``chunk`` of the ``frames`` at a time, so its
        activations never exist for the whole batch (gradient caching, Gao et al., 2021):

        1. encode every frame without a graph, chunk by chunk;
        2. backpropagate the loss from those features, as a leaf, into the MLP and the features;
        3. re-encode each chunk with a graph and backpropagate its slice of the features'
           gradient into the encoder, then free that chunk's graph.

        The gradients are those of encoding each chunk in its own forward pass: exact where
        the encoder has no batch norm (conv), per-chunk statistics where it has (resnet50, as
        ghost batch norm). The running statistics are updated once per chunk, in step 1."""
        encoder = self.policy.encoder
        assert encoder is not None  # train_step chunks only a policy with an encoder
        chunks = frames.reshape(-1, *frames.shape[-3:]).split(chunk)
        with torch.no_grad(), self._autocast():
            features = torch.cat([encoder(part) for part in chunks]).reshape(*frames.shape[:-3], -1)
        features.requires_grad_()
        after_first_pass = [(buffer, buffer.clone()) for buffer in encoder.buffers()]
        loss, metrics = self.loss(batch, features=features)
        loss.backward()
        assert features.grad is not None  # features requires grad and the loss uses it
        gradients = features.grad.reshape(-1, features.shape[-1]).split(chunk)
        for part, gradient in zip(chunks, gradients, strict=True):
            with self._autocast():
                encoded = encoder(part)
            encoded.backward(gradient)
        with torch.no_grad():
            for buffer, saved in after_first_pass:  # undo step 3's second running-stats update
                buffer.copy_(saved)
        return metrics

    def loss(self, batch: PairBatch, features: torch.Tensor | None = None
             ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
        """The step's loss and metrics; ``features`` = the encoder's output for
        ``batch.policy_inputs`` when it was computed apart (``_chunked_backward``)."""
        cfg = self.config
        with self._autocast():
            if features is None:
                mean, log_std = self.policy(batch.policy_inputs)
            else:
                mean, log_std = self.policy.head(features)
        batch_size = batch.actions.shape[0]
        pos_mean = mean[:batch_size]
        pos_log_std = None if log_std is None else log_std[:batch_size]
        logp_pos = log_prob(pos_mean, pos_log_std, batch.actions)
        if batch.neg_states is None:
            # Degraded copies share the positive's states: broadcast its (μ, σ) over M copies.
            logp_neg = log_prob(pos_mean.unsqueeze(1),
                                None if pos_log_std is None else pos_log_std.unsqueeze(1),
                                batch.neg_actions)
        else:
            logp_neg = log_prob(mean[batch_size:], None if log_std is None else
                                log_std[batch_size:], batch.neg_actions[:, 0]).unsqueeze(1)
        s_pos, s_neg, logits = pair_logits(logp_pos, logp_neg, alpha=cfg.alpha, gamma=cfg.gamma,
                                           lam=cfg.lam, mask=batch.mask, neg_mask=batch.neg_mask)
        terms = StepTerms(logp_pos=logp_pos, s_pos=s_pos, s_neg=s_neg, logits=logits,
                          mask=batch.mask, pos_mean=pos_mean, pos_log_std=pos_log_std,
                          actions=batch.actions)
        # CPL's BC pretraining: the step counter (restored on resume) decides the phase, and
        # the BC loss is the one algo=bc minimises, under the same policy form.
        bc_phase = self.step < cfg.bc_steps
        loss = terms.bc_loss if bc_phase else self.algorithm.loss(terms, cfg)
        metrics = self.algorithm.metrics(terms, loss)
        metrics["train/bc_phase"] = torch.tensor(float(bc_phase))
        return loss, metrics

    def _autocast(self) -> Any:
        if self.config.precision == "bf16":
            return torch.autocast(self.device.type, dtype=torch.bfloat16)
        return nullcontext()

    # -- the loop ---------------------------------------------------------------------------
    def fit(
        self,
        *,
        evaluate: Evaluate | None = None,
        checkpoint_path: str | Path | None = None,
        progress: bool = False,
        until: int | None = None,
    ) -> dict[str, float]:
        """Trains from the current step to ``until`` (default ``config.steps``); returns the
        last train and eval metrics. Evaluates every ``eval_every`` steps and at the end;
        checkpoints every ``checkpoint_every`` steps and at the end when ``checkpoint_path``
        is given."""
        cfg = self.config
        until = cfg.steps if until is None else min(until, cfg.steps)
        summary: dict[str, float] = {}
        totals: dict[str, torch.Tensor] = {}
        count = 0
        bar = tqdm(total=until, initial=self.step, disable=not progress, desc="train",
                   unit="step", dynamic_ncols=True)
        evaluated_at = -1
        while self.step < until:
            try:
                metrics = self.train_step()
            except torch.OutOfMemoryError as error:
                raise PreforlError(self._out_of_memory_message(error)) from None
            for name, value in metrics.items():
                totals[name] = totals.get(name, 0) + value
            count += 1
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == until:
                logged = {name: float(total) / count for name, total in totals.items()}
                self.logger.log_metrics(logged, self.step)
                summary.update(logged)
                bar.set_postfix(loss=f"{logged['train/loss']:.4f}",
                                acc=f"{logged['train/accuracy']:.2f}")
                totals, count = {}, 0
            if evaluate and cfg.eval_every and self.step % cfg.eval_every == 0:
                summary.update(self.run_evaluation(evaluate))
                evaluated_at = self.step
            if checkpoint_path and cfg.checkpoint_every and self.step % cfg.checkpoint_every == 0:
                self.save(checkpoint_path)
        bar.close()
        if evaluate and evaluated_at != self.step:
            summary.update(self.run_evaluation(evaluate))
        if checkpoint_path:
            self.save(checkpoint_path)
        return summary

    def _out_of_memory_message(self, error: torch.OutOfMemoryError) -> str:
        cfg = self.config
        if cfg.obs == "image":
            frames = cfg.batch_size * cfg.k * (2 if self.sampler.negatives.own_states else 1)
            fix = (f"set encoder_chunk to encode fewer of the step's {frames} frames at a time "
                   f"(e.g. --set encoder_chunk=400; see the README's image section), or lower "
                   f"batch_size")
        else:
            fix = "lower batch_size or k, or use precision=bf16"
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else "no details"
        return (f"out of {self.device.type} memory at step {self.step + 1} ({first_line}); {fix}. "
                f"A resumed run continues from its last checkpoint")

    def run_evaluation(self, evaluate: Evaluate) -> dict[str, float]:
        """Evaluates the current policy and logs ``eval/*`` at the current step."""
        self.policy.eval()
        with torch.no_grad():
            results = {f"eval/{name}": float(value) for name, value in evaluate(self.policy).items()}
        self.policy.train()
        self.logger.log_metrics(results, self.step)
        return results

    # -- checkpoints ------------------------------------------------------------------------
    def state_dict(self) -> dict[str, Any]:
        return {
            "step": self.step,
            "config": self.config.to_params(),
            "policy_init": self.policy.init_args,
            "policy": self.policy.state_dict(),
            "optimizer": self.optimizer.state_dict(),
            "generator": self.generator.get_state(),
            "noise": self.noise.get_state(),
            "rng": rng_state(),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        current = self.config.to_params()
        changed = sorted(name for name, value in state["config"].items()
                         if name not in SCHEDULE_FIELDS and current.get(name) != value)
        if changed:
            raise ValueError(
                f"the checkpoint was written with other hyperparameters ({', '.join(changed)})")
        self.policy.load_state_dict(state["policy"])
        self.optimizer.load_state_dict(state["optimizer"])
        self.generator.set_state(state["generator"])
        self.noise.set_state(state["noise"])
        set_rng_state(state["rng"])
        self.step = int(state["step"])

    def save(self, path: str | Path) -> None:
        """Writes atomically: a crash mid-write leaves the previous checkpoint intact."""
        path = Path(path)
        tmp = path.with_name(path.name + ".tmp")
        torch.save(self.state_dict(), tmp)
        os.replace(tmp, path)

    def load(self, path: str | Path) -> None:
        self.load_state_dict(read_checkpoint(path))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint's content, read as data only (``torch.load(weights_only=True)``: tensors,
    numbers, strings and containers of them), so a checkpoint from elsewhere cannot run code.
    One that holds anything else, such as one written before RNG states were stored as
    tensors, is refused with a message naming the file."""
    try:
        return dict(torch.load(path, map_location="cpu", weights_only=True))
    except pickle.UnpicklingError:
        raise PreforlError(
            f"checkpoint {path} holds pickled Python objects, not only tensors and plain data, "
            f"so it is not loaded (that could run arbitrary code); it was written by another "
            f"program or by preforl before 2026-12-15: delete it to start the run from step 0, "
            f"or retrain") from None
