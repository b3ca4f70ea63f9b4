"""Times the real trainer step (segment sampling, degradation, forward, backward, Adam) and
compares it with this machine's measured matmul peak.

    python benchmarks/train_step.py                      # MetaWorld and Adroit sizes, fp32+bf16
    python benchmarks/train_step.py --obs-dim 39 --act-dim 4 --hidden 1024,1024,1024 \
        --batch-size 64 --k 100 --precision bf16 --json  # one setting; JSON on the last line
    python benchmarks/train_step.py --obs image --encoder conv --precision bf16 --json
    python benchmarks/train_step.py --obs image --encoder resnet50 --encoder-chunk 400 \
        --warmup 0 --min-steps 2 --seconds 0 --precision bf16   # Table 11's size (6400 frames)

FLOPs are the step's necessary matmul work: forward 2·N·Σ(in·out) over the layers for the
N = batch·k positive states (one pass serves every negative), backward twice that minus the
input gradient of the first layer, which nothing needs. With ``--obs image`` (84x84 uint8
frames, the ``metaworld-image`` preset: Table 11's batch 64 and k 100) the encoder's
convolutions count too: FLOPs are then those torch's FlopCounterMode sees in one step
(convolutions and matmuls, forward and backward; autograd computes no gradient for the frames;
with ``--encoder-chunk`` the encoder's second forward pass too). Peak memory: the process's
peak resident set (CPU; it includes the dataset and every setting timed before) or the CUDA
allocator's peak for the setting.
"""

from __future__ import annotations

import argparse
import json
import resource
import sys
import time
from pathlib import Path

import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from preforl.config import TrainConfig  # noqa: E402
from preforl.data.synthetic import synthetic_dataset  # noqa: E402
from preforl.inference import bf16_kernels_available  # noqa: E402
from preforl.trainer import Trainer, resolve_device  # noqa: E402

PRESETS = {  # the paper's sizes (Tables 10 and 11)
    "metaworld": dict(obs_dim=39, act_dim=4, hidden=(1024, 1024, 1024), batch_size=64, k=100,
                      operators="action", trajectories=50, failures=0),
    "adroit": dict(obs_dim=39, act_dim=28, hidden=(1024, 1024, 1024), batch_size=20, k=64,
                   operators="action+state", trajectories=100, failures=100),
}
IMAGE_PRESET = "metaworld-image"  # Table 11: the metaworld sizes on 84x84 frames


def step_flops(obs_dim: int, act_dim: int, hidden: tuple[int, ...], states: int) -> float:
    sizes = [obs_dim, *hidden, act_dim]
    forward = sum(2 * states * a * b for a, b in zip(sizes[:-1], sizes[1:], strict=True))
    return 3 * forward - 2 * states * sizes[0] * sizes[1]


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def matmul_peak(dtype: torch.dtype, device: torch.device, size: int = 2048,
                seconds: float = 2.0) -> float:
    """Best FLOP/s of a square matmul over a few timed bursts."""
    size = size if device.type == "cpu" else 8192
    a = torch.randn(size, size, device=device).to(dtype)
    b = torch.randn(size, size, device=device).to(dtype)
    for _ in range(3):
        a @ b
    best = 0.0
    deadline = time.perf_counter() + seconds
    while time.perf_counter() < deadline:
        synchronize(device)
        start = time.perf_counter()
        for _ in range(5):
            a @ b
        synchronize(device)
        best = max(best, 5 * 2 * size**3 / (time.perf_counter() - start))
    return best


def precision_peak(precision: str, device: torch.device) -> float:
    """The matmul peak of a precision; 0 for bf16 on a CPU without bf16 kernels (no peak to
    compare with: the emulated matmul takes minutes to time and means nothing)."""
    if precision == "bf16" and device.type == "cpu" and not bf16_kernels_available():
        return 0.0
    return matmul_peak(torch.bfloat16 if precision == "bf16" else torch.float32, device)


def _percent(fraction: float | None) -> str:
    return "   —" if fraction is None else f"{100 * fraction:4.1f}%"


def peak_memory_gib(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2**30
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB on Linux


def counted_flops(trainer: Trainer) -> float:
    """Convolution and matmul FLOPs of one real step, forward and backward."""
    with FlopCounterMode(display=False) as counter:
        trainer.train_step()
    return float(counter.get_total_flops())


def time_steps(trainer: Trainer, warmup: int, seconds: float, min_steps: int = 5) -> float:
    for _ in range(warmup):
        trainer.train_step()
    synchronize(trainer.device)
    count, start = 0, time.perf_counter()
    while time.perf_counter() - start < seconds or count < min_steps:
        trainer.train_step()
        count += 1
        synchronize(trainer.device)
    return count / (time.perf_counter() - start)


def bench(obs_dim: int, act_dim: int, hidden: tuple[int, ...], batch_size: int, k: int,
          precision: str, operators: str = "action", trajectories: int = 50, failures: int = 0,
          seconds: float = 10.0, peaks: dict[str, float] | None = None, obs: str = "state",
          encoder: str = "conv", warmup: int = 5, min_steps: int = 5, encoder_chunk: int = 0,
          device: str = "cpu") -> dict:
    image = obs == "image"
    dataset = synthetic_dataset(obs_dim, act_dim, trajectories, failures, images=image)
    config = TrainConfig(hidden=hidden, batch_size=batch_size, k=k, window=max(k, 200),
                         precision=precision, operators=operators, eval_episodes=0, obs=obs,
                         encoder=encoder, pretrained=False,  # random weights: same speed
                         encoder_chunk=encoder_chunk)
    trainer = Trainer.create(config, dataset, device=device)
    if trainer.device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(trainer.device)
    if image:  # the counted step is also the first warm-up step
        flops, warmup = counted_flops(trainer), max(warmup - 1, 0)
    else:
        flops = step_flops(obs_dim, act_dim, hidden, batch_size * k)
    steps_per_s = time_steps(trainer, warmup=warmup, seconds=seconds, min_steps=min_steps)
    peaks = peaks or {}
    peak = peaks.get(precision)
    if peak is None:
        peak = precision_peak(precision, trainer.device)
    return {"device": str(trainer.device), "obs": obs, "encoder": encoder if image else None,
            "encoder_chunk": encoder_chunk if image else None, "obs_dim": obs_dim,
            "act_dim": act_dim, "hidden": list(hidden), "batch_size": batch_size, "k": k,
            "precision": precision, "operators": operators, "threads": torch.get_num_threads(),
            "steps_per_s": steps_per_s,
            "states_per_s": steps_per_s * batch_size * k,  # positive states or frames
            "flops_per_step": flops, "achieved_flops": flops * steps_per_s, "peak_flops": peak,
            "fraction_of_peak": flops * steps_per_s / peak if peak else None,
            "peak_memory_gib": peak_memory_gib(trainer.device)}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--obs-dim", type=int)
    parser.add_argument("--act-dim", type=int)
    parser.add_argument("--hidden", type=lambda s: tuple(int(h) for h in s.split(",")))
    parser.add_argument("--batch-size", type=int)
    parser.add_argument("--k", type=int)
    parser.add_argument("--precision", choices=("fp32", "bf16"))
    parser.add_argument("--operators", choices=("action", "state", "action+state"))
    parser.add_argument("--preset", choices=tuple(PRESETS), default="metaworld",
                        help="sizes not given on the command line come from this preset")
    parser.add_argument("--obs", choices=("state", "image"), default="state",
                        help=f"image: 84x84 frames through --encoder ({IMAGE_PRESET} sizes)")
    parser.add_argument("--encoder", choices=("conv", "resnet50"), default="conv")
    parser.add_argument("--encoder-chunk", type=int, default=0,
                        help="frames per encoder pass (the encoder_chunk hyperparameter)")
    parser.add_argument("--device", default="cpu", help="cpu | cuda | auto")
    parser.add_argument("--seconds", type=float, default=10.0, help="timed seconds per setting")
    parser.add_argument("--warmup", type=int, default=5, help="untimed steps first")
    parser.add_argument("--min-steps", type=int, default=5, help="timed steps at least")
    parser.add_argument("--json", action="store_true", help="one JSON object on the last line")
    args = parser.parse_args()

    given = {name: getattr(args, name) for name in
             ("obs_dim", "act_dim", "hidden", "batch_size", "k", "operators")
             if getattr(args, name) is not None}
    single = bool(given) or args.precision is not None or args.json or args.obs == "image"
    device = resolve_device(args.device)
    peaks = {precision: precision_peak(precision, device) for precision in ("fp32", "bf16")}
    where = f"{torch.get_num_threads()} threads" if device.type == "cpu" else str(device)
    bf16 = (f"{peaks['bf16'] / 1e9:.0f} GFLOP/s" if peaks["bf16"] else
            "none: this CPU has no bf16 matmul kernels (AVX-512 BF16 or AMX), bf16 is emulated "
            "and slow; train in fp32 here (precision=auto does)")
    print(f"matmul peak ({where}): fp32 {peaks['fp32'] / 1e9:.0f} GFLOP/s, bf16 {bf16}")
    precisions = (args.precision,) if args.precision else ("fp32", "bf16")
    if args.obs == "image":
        settings = [(IMAGE_PRESET, precision) for precision in precisions]
    else:
        settings = ([(args.preset, args.precision or "bf16")] if single else
                    [(p, prec) for p in PRESETS for prec in ("fp32", "bf16")])
    results = []
    for preset, precision in settings:
        sizes = {**PRESETS[preset.removesuffix("-image")], **given}
        result = bench(precision=precision, seconds=args.seconds, peaks=peaks, obs=args.obs,
                       encoder=args.encoder, warmup=args.warmup, min_steps=args.min_steps,
                       encoder_chunk=args.encoder_chunk, device=str(device), **sizes)
        result["fp32_peak_flops"], result["bf16_peak_flops"] = peaks["fp32"], peaks["bf16"]
        results.append(result)
        if args.obs == "image":
            preset = f"{args.encoder} b{result['batch_size']} k{result['k']}" + (
                f" chunk {args.encoder_chunk}" if args.encoder_chunk else "")
        print(f"{preset:>9} {precision}: {result['steps_per_s']:7.3g} steps/s "
              f"({1 / result['steps_per_s']:.3g} s/step)  "
              f"{result['flops_per_step'] / 1e9:6.1f} GFLOP/step  "
              f"{result['achieved_flops'] / 1e9:6.0f} GFLOP/s = "
              f"{_percent(result['fraction_of_peak'])} of the {precision} peak  "
              f"peak memory {result['peak_memory_gib']:.1f} GiB")
    if args.json:
        print(json.dumps(results[0] if len(results) == 1 else results))


if __name__ == "__main__":
    main()
