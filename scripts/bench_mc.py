"""MC-dropout cost: head-only sampling versus one deterministic pass and versus naive MC.

    python scripts/bench_mc.py [--checkpoint runs/x.pt] [--frames 4] [--repeats 3] [--skip-paper] [--skip-naive] [--device cuda]

Prints, for the default CPU configuration and for the paper grid (1000 x 600, widths
64-512), ms per frame of: one deterministic pass, head-only MC at N = 10, 20, 40, and naive
MC at N = 40 (N complete forward passes); the ratios MC40 / deterministic and naive /
head-only; and the proposals the head sees. ``gemm40`` is the floor of the pruned MC head:
its 40 passes' matrix products alone, on weight blocks gathered beforehand (no gather, no
masking, no stacking), so ``floor/det`` = (det + gemm40) / det is the least MC40 / det any
implementation of these multiply-adds with torch's GEMM reaches here. With ``--profile`` it also prints where the
head-only MC time goes. Weights are untrained unless a checkpoint is given (the cost does
not depend on the weights, only on the number of proposals, which is fixed by top-k).
With ``--device cuda`` everything runs on the GPU and each timed call waits for it
(``torch.cuda.synchronize``) before the clock is read; the table is the same.
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch

from alwork.process_setup import set_up_process
from alwork.data.bev import BevGrid, encode_bev
from alwork.uncertainty.mc import mc_predict
from alwork.model import ModelConfig
from alwork.sim import LidarConfig, domain_config, simulate_frame
from alwork.model.train import build_detector, load_detector


def _sync(device: torch.device) -> None:
    # CUDA kernels run asynchronously: a clock read before they finish times the launch.
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def best_ms(fn, repeats: int, device: torch.device = torch.device("cpu")) -> float:
    """Best of ``repeats`` wall times in ms: the run least disturbed by other load."""
    fn()  # warm-up
    _sync(device)
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        _sync(device)
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


@torch.no_grad()
def gemm_floor_ms(head, h1: torch.Tensor, n: int, repeats: int, device: torch.device) -> float:
    """ms of the ``n`` pruned passes' matmuls alone on ``h1 [R, F]`` (masks shared by the
    rows, as mc_predict draws them): the weights' kept blocks are gathered before the clock."""
    g = torch.Generator().manual_seed(0)
    masks = head.draw_masks((n, 1, h1.shape[1]), g, h1.device)
    outs = [head.cls, head.reg] + ([head.log_var] if head.log_var is not None else [])
    w_out = torch.cat([o.weight for o in outs])
    blocks = []
    for i in range(n):
        k1, k2, k3 = (torch.nonzero(m[i, 0]).flatten() for m in masks)
        blocks.append((h1.index_select(1, k1).contiguous(),
                       head.fc2.weight[k2][:, k1].contiguous(), head.fc3.weight[k3][:, k2].contiguous(),
                       w_out[:, k3].contiguous()))

    def run() -> None:
        for x, w2, w3, wo in blocks:
            torch.mm(torch.mm(torch.mm(x, w2.t()), w3.t()), wo.t())

    return best_ms(run, repeats, device)


@torch.no_grad()
def naive_mc(model, bev: torch.Tensor, n: int, g: torch.Generator) -> None:
    """N complete passes: backbone, RPN, ROI features and head, every time."""
    for _ in range(n):
        f = model.features(bev)
        masks = model.head.draw_masks(tuple(f.h1.shape), g, f.h1.device)
        model.head(f.h1, masks=masks)


def bench(name: str, model, grid: BevGrid, frames: int, repeats: int, profile: bool, naive: bool = True) -> dict:
    model.eval()
    device = model.device
    cfg = domain_config("highway", {})
    bev = torch.from_numpy(np.stack([
        encode_bev(simulate_frame(cfg, LidarConfig(), 0, i).points, grid) for i in range(frames)
    ])).to(device)
    one = bev[:1]
    with torch.no_grad():
        feats = model.features(one)
    proposals = feats.counts[0]
    row = {"config": name, "proposals": proposals}
    with torch.no_grad():
        row["det"] = best_ms(lambda: model(one), repeats, device)
    for n in (10, 20, 40):
        row[f"mc{n}"] = best_ms(lambda n=n: mc_predict(model, one, n, seed=0), repeats, device)
    g = torch.Generator().manual_seed(0)  # a CPU generator, as mc_predict's: masks are moved
    row["naive40"] = (best_ms(lambda: naive_mc(model, one, 40, g), max(1, repeats // 2), device)
                      if naive else float("nan"))
    row["gemm40"] = gemm_floor_ms(model.head, feats.h1[:proposals], 40, repeats, device)
    row["mc40/det"] = row["mc40"] / row["det"]
    row["floor/det"] = (row["det"] + row["gemm40"]) / row["det"]
    row["naive40/mc40"] = row["naive40"] / row["mc40"]
    if profile:
        from torch.profiler import ProfilerActivity, profile as prof

        activities = [ProfilerActivity.CPU] + ([ProfilerActivity.CUDA] if device.type == "cuda" else [])
        with prof(activities=activities) as p:
            mc_predict(model, one, 40, seed=0)
            _sync(device)
        key = "self_cuda_time_total" if device.type == "cuda" else "self_cpu_time_total"
        print(f"\n{name}: where head-only MC40 spends its time")
        print(p.key_averages().table(sort_by=key, row_limit=12))
    return row


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--checkpoint", default=None, help="default-config checkpoint (else untrained)")
    ap.add_argument("--frames", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--skip-paper", action="store_true")
    ap.add_argument("--profile", action="store_true")
    ap.add_argument("--skip-naive", action="store_true", help="no naive MC40 (40 whole passes: minutes on the paper grid)")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the models run")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device cuda: torch {torch.__version__} sees no usable GPU here")
    device = torch.device(args.device)
    rows = []
    if args.checkpoint:
        model, _ = load_detector(args.checkpoint, device)
        grid = model.grid
    else:
        grid = BevGrid()
        model = build_detector(ModelConfig(variant="epistemic"), grid, seed=0).to(device)
    rows.append(bench(f"default {grid.height}x{grid.width} x{model.config.width_multiplier}",
                      model, grid, args.frames, args.repeats, args.profile, not args.skip_naive))
    if not args.skip_paper:
        paper = BevGrid(x_range=(0.0, 100.0), y_range=(-30.0, 30.0), resolution=0.1)
        pmodel = build_detector(ModelConfig(variant="epistemic", width_multiplier=1.0), paper, seed=0).to(device)
        rows.append(bench("paper 1000x600 x1.0", pmodel, paper, 1, 1, args.profile, not args.skip_naive))
    cols = ["config", "proposals", "det", "mc10", "mc20", "mc40", "naive40", "gemm40", "mc40/det",
            "floor/det", "naive40/mc40"]
    print(f"\ntorch {torch.__version__}, {torch.get_num_threads()} threads; ms per frame (best of repeats)\n")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for r in rows:
        print("| " + " | ".join(f"{r[c]:.1f}" if isinstance(r[c], float) else str(r[c]) for c in cols) + " |")


if __name__ == "__main__":
    main()
