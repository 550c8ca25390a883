"""Time the detector: eval forward and one training step, today's path against the original.

    python scripts/bench_model.py --threads 1                       # default grid, x0.25
    python scripts/bench_model.py --threads 1 --paper --repeat 2    # 1000 x 600, x1.0
    python scripts/bench_model.py --device cuda                     # on the GPU

Two set-ups with the same initial weights run in the same process, their repeats
interleaved so load from other processes hits both alike; each time is the best of
``--repeat`` runs (after a warm-up), and only ratios are meant to be compared:

- ``original``: the code as it was before the speed work: ``model.roi_align =
  "grid_sample"``, ``model.channels_last = false``, 128 head ROIs per frame, Adam's
  per-parameter loop (``train.fused_adam = false``), and (patched
  in for its jobs only) NMS that resolves every proposal before the top ones are cut and
  the IoU of every anchor with every box on broadcast ``[N, M, 2]`` slices;
- ``current``: the library's defaults, with ``--paper`` as ``configs/paper.toml`` sets them
  (``channels_last = false``: at widths 64-512 it slows the convolutions' backward);
  ``--set KEY=INT`` changes one integer model setting of it, e.g. ``head_batch_size=128``
  or ``channels_last=1``.

Printed (Markdown table): eval forward of 1 frame and of the training batch, the training
step (forward + backward + Adam), the step's cost in eval forwards of its batch, and the
speed-up current / original; and the convolutions alone (backbone and RPN head: eval
forward, forward + backward), whose forward + backward over the whole eval forward is a
floor under the step's ratio. A random BEV is a fair load: the cost does not depend on the
scan, only on the grid and widths (proposal counts are capped by the config).
With ``--device cuda`` every timed job ends with ``torch.cuda.synchronize`` before the
clock is read (kernels run asynchronously); the anchor/ROI sampling and dropout streams
stay CPU generators, as in training.
"""

from __future__ import annotations

import argparse
import time
from contextlib import ExitStack, contextmanager
from dataclasses import replace
from typing import Callable, Iterator
from unittest import mock

import torch

from alwork.process_setup import set_up_process
import alwork.model.detector as detector_module
import alwork.model.rpn as rpn_module
from alwork.data.bev import BevGrid
from alwork.geometry_torch import _aligned_iou, nms_aligned, nms_bev
from alwork.model import Detector, ModelConfig
from alwork.model.train import TrainConfig, make_optimizer

ORIGINAL_MODEL = {"roi_align": "grid_sample", "channels_last": False, "head_batch_size": 128}
ORIGINAL_TRAIN = {"fused_adam": False}


@contextmanager
def original_code_paths() -> Iterator[None]:
    """The pre-speed-work NMS (every box resolved, then cut) and anchor IoU, patched into
    the detector's modules while the original set-up's jobs run."""
    def full_nms(fn):
        return lambda boxes, scores, iou, max_keep=None: fn(boxes, scores, iou)[:max_keep]

    with ExitStack() as stack:
        stack.enter_context(mock.patch.object(rpn_module, "nms_aligned", full_nms(nms_aligned)))
        stack.enter_context(mock.patch.object(detector_module, "nms_bev", full_nms(nms_bev)))
        stack.enter_context(mock.patch.object(
            detector_module, "iou_aligned", lambda a, b: _aligned_iou(a[:, None, :], b[None, :, :])))
        stack.enter_context(mock.patch.object(
            detector_module, "grid_anchor_iou",
            lambda boxes, *rest: _aligned_iou(rest[-1][:, None, :], boxes[None, :, :])))
        yield

# Two cars per frame so every loss term is exercised.
CARS = [[20.0, 3.0, -0.95, 3.9, 1.6, 1.56, 0.3], [30.0, -4.0, -0.95, 4.2, 1.7, 1.5, -1.0]]


class Setup:
    """One detector + optimiser and its timed closures (eval forward 1 / B frames, a step)."""

    def __init__(self, name: str, cfg: ModelConfig, train_cfg: TrainConfig, grid: BevGrid,
                 state: dict, bev: torch.Tensor, device: torch.device, original: bool = False) -> None:
        self.name = name
        self.original = original
        self.det = Detector(cfg, grid).to(device)
        self.det.load_state_dict(state)
        self.opt = make_optimizer(self.det, train_cfg)
        self.bev = bev
        self.targets = [torch.tensor(CARS, device=device) for _ in range(bev.shape[0])]
        self.gen = torch.Generator(device="cpu").manual_seed(1)
        self.device = device
        self.times: dict[str, list[float]] = {"forward 1": [], "forward B": [], "train step": [],
                                              "convolutions B": [], "convolutions step": []}

    def _sync(self) -> None:
        if self.device.type == "cuda":
            torch.cuda.synchronize()

    def forward(self, frames: int) -> None:
        with torch.no_grad():
            self.det.eval()(self.bev[:frames])
        self._sync()

    def train_step(self) -> None:
        self.det.train()
        loss = self.det(self.bev, self.targets, generator=self.gen)
        self.opt.zero_grad(set_to_none=True)
        loss["total"].backward()
        self.opt.step()
        self._sync()

    def convolutions(self) -> torch.Tensor:
        """The detector's convolutions alone, backbone and RPN head; a scalar of them."""
        features = self.det.backbone(self.bev)
        objectness, deltas = self.det.rpn(features)
        return features.float().square().mean() + objectness.square().mean() + deltas.square().mean()

    def convolutions_forward(self) -> None:
        with torch.no_grad():
            self.det.eval()
            self.convolutions()
        self._sync()

    def convolutions_step(self) -> None:
        """Forward and backward of the convolutions alone (no optimiser): their share of a
        step, which no change to the detector's other parts (ROI align, targets, losses,
        head, Adam) can lower."""
        self.det.train()
        self.det.zero_grad(set_to_none=True)
        self.convolutions().backward()
        self._sync()

    def jobs(self) -> dict[str, Callable[[], None]]:
        b = self.bev.shape[0]
        jobs = {"forward 1": lambda: self.forward(1), "forward B": lambda: self.forward(b),
                "train step": self.train_step, "convolutions B": self.convolutions_forward,
                "convolutions step": self.convolutions_step}
        if not self.original:
            return jobs

        def in_original_paths(job: Callable[[], None]) -> Callable[[], None]:
            def run() -> None:
                with original_code_paths():
                    job()
            return run
        return {key: in_original_paths(job) for key, job in jobs.items()}

    def best(self, key: str) -> float:
        return min(self.times[key])


def run(setups: list[Setup], repeat: int) -> None:
    """Warm up every job once, then ``repeat`` rounds of every job of every set-up in turn."""
    for s in setups:
        for job in s.jobs().values():
            job()
    for _ in range(repeat):
        for key in setups[0].times:
            for s in setups:
                t = time.perf_counter()
                s.jobs()[key]()
                s.times[key].append((time.perf_counter() - t) * 1000.0)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--paper", action="store_true", help="paper grid (1000 x 600) and widths 64-512")
    ap.add_argument("--repeat", type=int, default=5, help="timed runs per job (best is kept)")
    ap.add_argument("--batch", type=int, default=2, help="frames per training step")
    ap.add_argument("--threads", type=int, default=0, help="torch intra-op threads (0: leave)")
    ap.add_argument("--device", choices=["cpu", "cuda"], default="cpu", help="where the detectors run")
    ap.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=INT",
                    help="an integer model setting for the current set-up, e.g. head_batch_size=64")
    args = ap.parse_args()
    set_up_process()  # this script is a process edge: compute as the CLI does
    if args.device == "cuda" and not torch.cuda.is_available():
        ap.error(f"--device cuda: torch {torch.__version__} sees no usable GPU here")
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.paper:
        grid = BevGrid(x_range=(0.0, 100.0), y_range=(-30.0, 30.0), z_range=(-3.5, 0.6), resolution=0.1)
        cfg = ModelConfig(width_multiplier=1.0, channels_last=False)  # as configs/paper.toml
    else:
        grid = BevGrid()
        cfg = ModelConfig()
    device = torch.device(args.device)
    gen = torch.Generator(device="cpu").manual_seed(0)
    torch.manual_seed(0)
    state = Detector(cfg, grid).state_dict()
    bev = torch.rand((args.batch, *grid.shape), generator=gen).to(device)
    train_cfg = TrainConfig(lr=1e-3)
    current_model = {}
    for item in args.overrides:
        key, _, value = item.partition("=")
        current_model[key] = int(value)
    setups = [
        Setup("original", replace(cfg, **ORIGINAL_MODEL), replace(train_cfg, **ORIGINAL_TRAIN),
              grid, state, bev, device, original=True),
        Setup("current", replace(cfg, **current_model), train_cfg, grid, state, bev, device),
    ]
    run(setups, args.repeat)

    det = setups[1].det
    c = det.config
    print(f"grid {grid.height} x {grid.width}, widths {cfg.widths}, threads {torch.get_num_threads()}, "
          f"device {device}, best of {args.repeat}")
    print(f"current: roi_align {c.roi_align}, channels_last {c.channels_last}, fused Adam "
          f"{setups[1].opt.defaults.get('fused')}, head ROIs {c.head_batch_size} per frame "
          f"(original {setups[0].det.config.head_batch_size})")
    print(f"anchors {det.anchors.shape[0]}, proposals <= {cfg.rpn_post_nms_top_n_train} train / "
          f"{cfg.rpn_post_nms_top_n_test} test per frame, parameters {sum(p.numel() for p in det.parameters())}")
    b = args.batch
    print(f"\n| ms | {' | '.join(s.name for s in setups)} | current / original |")
    print("| --- | --- | --- | --- |")
    rows = [("eval forward, 1 frame", "forward 1"), (f"eval forward, {b} frames", "forward B"),
            (f"train step, batch {b}", "train step"),
            (f"convolutions alone (backbone + RPN), eval forward of {b}", "convolutions B"),
            (f"convolutions alone, forward + backward of {b}", "convolutions step")]
    for label, key in rows:
        old, new = (s.best(key) for s in setups)
        print(f"| {label} | {old:.1f} | {new:.1f} | {new / old:.2f} |")
    per_fwd = [s.best("train step") / s.best("forward B") for s in setups]
    print(f"| train step / eval forward of its batch | {per_fwd[0]:.2f} | {per_fwd[1]:.2f} | |")
    # A floor for the ratio above: the convolutions' forward + backward alone, over the
    # whole model's eval forward (the step also runs ROI align, the head, the losses, Adam).
    floor = [s.best("convolutions step") / s.best("forward B") for s in setups]
    print(f"| convolutions forward + backward / eval forward of the batch (floor) | {floor[0]:.2f} | {floor[1]:.2f} | |")
    speedup = setups[0].best("train step") / setups[1].best("train step")
    print(f"\ntraining speed-up (original step / current step): {speedup:.2f}x")


if __name__ == "__main__":
    main()
