"""Time the detector: eval forward per frame and one training step, on random BEVs.

    python scripts/bench_model.py                       # default grid, multiplier 0.25
    python scripts/bench_model.py --paper --repeat 1    # 1000 x 600 grid, multiplier 1.0

Prints a small table (milliseconds). A random BEV is a fair load: the cost does not depend
on the scan, only on the grid and widths (proposal counts are capped by the config).
"""

from __future__ import annotations

import argparse
import time

import torch

from alwork.bev import BevGrid
from alwork.model import Detector, ModelConfig


def timed(fn, repeat: int) -> float:
    """Median wall time of ``fn()`` in ms over ``repeat`` runs (after one warm-up run)."""
    fn()
    times = []
    for _ in range(repeat):
        t = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t) * 1000.0)
    return sorted(times)[len(times) // 2]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paper", action="store_true", help="paper grid (1000 x 600) and widths 64-512")
    ap.add_argument("--repeat", type=int, default=5)
    ap.add_argument("--batch", type=int, default=2, help="frames per training step")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: leave)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.paper:
        grid = BevGrid(x_range=(0.0, 100.0), y_range=(-30.0, 30.0), z_range=(-3.5, 0.6), resolution=0.1)
        cfg = ModelConfig(width_multiplier=1.0)
    else:
        grid = BevGrid()
        cfg = ModelConfig()
    device = torch.device(args.device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    det = Detector(cfg, grid).to(device)
    bev = torch.rand((args.batch, *grid.shape), generator=gen).to(device)
    # Two cars per frame so every loss term is exercised.
    car = [[20.0, 3.0, -0.95, 3.9, 1.6, 1.56, 0.3], [30.0, -4.0, -0.95, 4.2, 1.7, 1.5, -1.0]]
    targets = [torch.tensor(car, device=device) for _ in range(args.batch)]
    opt = torch.optim.Adam(det.parameters(), lr=1e-3)

    def sync() -> None:
        if device.type == "cuda":
            torch.cuda.synchronize()

    def forward() -> None:
        with torch.no_grad():
            det.eval()(bev[:1])
        sync()

    def train_step() -> None:
        det.train()
        loss = det(bev, targets, generator=gen)
        opt.zero_grad()
        loss["total"].backward()
        opt.step()
        sync()

    f_ms = timed(forward, args.repeat)
    t_ms = timed(train_step, args.repeat)
    print(f"grid {grid.height} x {grid.width}, widths {cfg.widths}, threads {torch.get_num_threads()}, device {device}")
    print(f"anchors {det.anchors.shape[0]}, proposals <= {cfg.rpn_post_nms_top_n_train} train / {cfg.rpn_post_nms_top_n_test} test per frame")
    print(f"parameters {sum(p.numel() for p in det.parameters())}")
    print(f"| forward, 1 frame | {f_ms:.1f} ms |")
    print(f"| train step, batch {args.batch} | {t_ms:.1f} ms |")


if __name__ == "__main__":
    main()
