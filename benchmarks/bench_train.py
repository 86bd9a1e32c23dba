"""Training throughput of geonav.ml.train against a plain torch SGD loop, measured in the same run.

Usage: ``.venv/bin/python benchmarks/bench_train.py [--patterns 12000] [--rounds 4] [--threads 2]``

The plain loop is the textbook one: a float32 tensor of already-normalised patches, a random
permutation per epoch, ``F.mse_loss`` and ``torch.optim.SGD``. Ours gathers uint8 batches,
normalises them on the fly, and (SDLM) re-estimates the diagonal Hessian on 500 patterns before every
epoch; its time includes that. Each round is one epoch of the baseline followed by one epoch of ours;
the table gives the best of the rounds for each and the median of the per-round ratios (the machine
is shared, so single runs are noisy). Test-split evaluation is excluded from both (ours
measures it separately and reports only training time as patterns/s).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from geonav.ml.model import Architecture, ReferenceCNN  # noqa: E402
from geonav.ml.train import TrainConfig, train_network  # noqa: E402


def plain_sgd(x: torch.Tensor, t: torch.Tensor, batch: int, epochs: int) -> float:
    torch.manual_seed(0)
    net = ReferenceCNN(Architecture())
    opt = torch.optim.SGD(net.parameters(), lr=0.01)
    n = x.shape[0]
    t0 = time.perf_counter()
    for _ in range(epochs):
        perm = torch.randperm(n)
        for i in range(0, n, batch):
            idx = perm[i:i + batch]
            loss = F.mse_loss(net(x[idx]), t[idx])
            opt.zero_grad()
            loss.backward()
            opt.step()
    return n * epochs / (time.perf_counter() - t0)


def ours(x8: np.ndarray, t: np.ndarray, batch: int, epochs: int, optimizer: str) -> float:
    """``optimizer`` "sdlm", "adam", or "sdlm+d4": SDLM with per-pattern dihedral augmentation."""
    net = ReferenceCNN(Architecture())
    optimizer, _, aug = optimizer.partition("+")
    cfg = TrainConfig(epochs=epochs, optimizer=optimizer, batch=batch, patience=epochs + 1, device="cpu",
                      augment="dihedral" if aug == "d4" else "none", threads=torch.get_num_threads())
    res = train_network(net, x8, t, x8[:256], t[:256], mean=np.full(3, 128.0), std=np.full(3, 50.0), config=cfg)
    return res.patterns_per_s


def autocast_ratio(batch: int, rounds: int = 5, steps: int = 20) -> tuple[float, float]:
    """Patterns/s of one plain SGD step (forward, MSE, backward, update) in fp32 and under
    ``torch.autocast("cpu", dtype=torch.bfloat16)``, interleaved; best of ``rounds`` each."""
    torch.manual_seed(0)
    net = ReferenceCNN(Architecture())
    opt = torch.optim.SGD(net.parameters(), lr=0.01)
    x, t = torch.randn(batch, 3, 29, 29), torch.randn(batch, 4).clamp(-1, 1)

    def step(bf16: bool) -> None:
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=bf16):
            y = net(x)
        loss = F.mse_loss(y.float(), t)
        opt.zero_grad()
        loss.backward()
        opt.step()

    best = {False: 0.0, True: 0.0}
    for _ in range(rounds):
        for bf16 in (False, True):
            step(bf16)
            t0 = time.perf_counter()
            for _ in range(steps):
                step(bf16)
            best[bf16] = max(best[bf16], steps * batch / (time.perf_counter() - t0))
    return best[False], best[True]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--patterns", type=int, default=12000, help="patterns per epoch (one epoch per round)")
    ap.add_argument("--rounds", type=int, default=4, help="alternating baseline/ours rounds per configuration")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--bf16-autocast", action="store_true",
                    help="only compare a plain SGD step in fp32 and under bf16 autocast (batch 64 and 256)")
    args = ap.parse_args()
    if args.bf16_autocast:
        torch.set_num_threads(args.threads)
        for batch in (64, 256):
            f32, b16 = autocast_ratio(batch)
            print(f"batch {batch}: fp32 {f32:.0f} patterns/s, bf16 autocast {b16:.0f} patterns/s, ratio {b16 / f32:.2f}")
        return
    torch.set_num_threads(args.threads)
    rng = np.random.default_rng(0)
    x8 = rng.integers(0, 256, size=(args.patterns, 3, 29, 29), dtype=np.uint8)
    t = np.where(rng.random((args.patterns, 4)) < 0.5, 1.0, -1.0).astype(np.float32)
    xf = (torch.from_numpy(x8).float() - 128.0) / 50.0
    tf = torch.from_numpy(t)
    rows = []
    for batch in (64, 256):
        for opt in ("sdlm", "sdlm+d4", "adam"):
            base, mine = [], []
            for _ in range(args.rounds):  # alternate, so both see the same machine load
                base.append(plain_sgd(xf, tf, batch, 1))
                mine.append(ours(x8, t, batch, 1, opt))
            ratios = np.array(mine) / np.array(base)
            rows.append((batch, opt, max(base), max(mine), max(mine) / max(base), float(np.median(ratios))))
    print(f"training throughput, {args.patterns} patterns per epoch, best of {args.rounds} alternating rounds, "
          f"{args.threads} threads, torch {torch.__version__}")
    print(f"{'batch':>5}  {'ours':<7}  {'plain SGD p/s':>13}  {'ours p/s':>9}  {'best/best':>9}  {'median ratio':>12}")
    for batch, opt, b, m, r, med in rows:
        print(f"{batch:>5}  {opt:<7}  {b:>13,.0f}  {m:>9,.0f}  {r:>9.2f}  {med:>12.2f}")


if __name__ == "__main__":
    main()
