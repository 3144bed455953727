"""Training-step time of the default `oft` planner with CPU flash attention vs plain matmul attention.

Why `train/loop.py` trains under `sdpa_kernel(SDPBackend.MATH)`: for these short token sequences
(67 tokens) the flash kernel's backward pass dominates a step on CPU. Steps alternate between the
two backends so drift on a shared machine hits both alike; prints each median and their ratio:

    python research/attention.py --steps 8 --threads 2
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch
from torch.nn.attention import SDPBackend, sdpa_kernel


def main() -> None:
    from svvla.server.oft import OFTConfig, OFTModel

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=8, help="timed steps per backend")
    parser.add_argument("--batch", type=int, default=64)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    cfg = OFTConfig()
    model = OFTModel(cfg)
    opt = torch.optim.AdamW(model.parameters(), 1e-4)
    images = {c: torch.rand(args.batch, 3, cfg.image_size, cfg.image_size) for c in cfg.cameras}
    words = torch.randint(1, cfg.vocab_size, (args.batch, cfg.max_words))
    proprio = torch.randn(args.batch, cfg.proprio_dim)

    def step(backend: SDPBackend) -> float:
        start = time.perf_counter()
        with sdpa_kernel(backend):
            with torch.autocast("cpu", dtype=torch.bfloat16):
                actions, _ = model(images, words, proprio)
            loss = actions.float().abs().mean()
            opt.zero_grad()
            loss.backward()
        opt.step()
        return time.perf_counter() - start

    backends = {"flash": SDPBackend.FLASH_ATTENTION, "math": SDPBackend.MATH}
    times: dict[str, list[float]] = {name: [] for name in backends}
    for backend in backends.values():  # warm-up
        step(backend)
    for _ in range(args.steps):
        for name, backend in backends.items():
            times[name].append(step(backend))
    med = {name: statistics.median(t) for name, t in times.items()}
    print(f"batch {args.batch}, {args.threads} threads, bf16 autocast, {args.steps} steps each (interleaved)")
    for name, t in med.items():
        print(f"  {name:5s} median {t * 1000:.0f} ms per training step")
    print(f"  flash / math = {med['flash'] / med['math']:.2f}x")


if __name__ == "__main__":
    main()
