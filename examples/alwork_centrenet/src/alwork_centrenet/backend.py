"""alwork's Backend for :class:`~alwork_centrenet.model.CentreNet`.

Built by alwork through the ``centrenet`` entry point (``[backend] factory = "centrenet"``)
with ``[backend] options`` (all optional): ``steps`` (training steps per round, 60),
``lr`` (Adam, 0.01), ``batch`` (frames per step, 8), ``mc_samples`` (dropout passes, 4),
``width`` (16), ``heads`` (2), ``range_m`` (40) and ``resolution`` (0.5 m) of its grid.

Scores (per frame, from the T x K heatmap samples p_s of each cell; binary entropies in
nats; a frame's score is the mean over its ``TOP_CELLS`` cells of highest value):
``se`` = H(mean_s p_s); ``mi`` = H(mean_s p_s) - mean_s H(p_s); ``softmax_entropy`` = H of
one deterministic pass (dropout off, heads averaged); ``n_detections`` = peaks of the
deterministic heatmap above ``THRESHOLD``; ``feature`` = the pooled body features. It has
no box regression, so ``tv`` and ``aleatoric`` are left out (strategies that need them
refuse, naming the column).

Metrics: a detection is a heatmap peak; it matches a ground-truth vehicle whose centre is
within ``MATCH_M`` metres (greedy, nearest first): ``f1_centre@2m``, ``precision_centre@2m``
and ``recall_centre@2m`` (not alwork's 3D-IoU F1, which needs boxes).

Determinism: every random stream is seeded from the experiment seed and a purpose
(``alwork.api.derive_seed``) inside ``torch.random.fork_rng``, so a round trains the same
weights again after a crash, and a frame's MC samples do not depend on its chunk.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch
import torch.nn.functional as F

from alwork.api import BackendContext, Evaluation, FrameRef, derive_seed, numpy_rng
from alwork.data.dataset import KittiDataset
from alwork_centrenet.bev import Grid, encode, heatmap
from alwork_centrenet.model import CentreNet

THRESHOLD = 0.3
MATCH_M = 2.0
TOP_CELLS = 16
DEFAULTS = {"steps": 60, "lr": 0.01, "batch": 8, "mc_samples": 4, "width": 16, "heads": 2,
            "range_m": 40.0, "resolution": 0.5}


def binary_entropy(p: torch.Tensor) -> torch.Tensor:
    p = p.clamp(1e-6, 1 - 1e-6)
    return -(p * p.log() + (1 - p) * (1 - p).log())


def top_mean(values: torch.Tensor, k: int = TOP_CELLS) -> float:
    flat = values.reshape(-1)
    return float(flat.topk(min(k, flat.numel())).values.mean())


def peaks(prob: torch.Tensor, threshold: float = THRESHOLD) -> torch.Tensor:
    """``[N, 2]`` (row, col) of local maxima of an ``[H, W]`` map above ``threshold``."""
    pooled = F.max_pool2d(prob[None, None], 3, stride=1, padding=1)[0, 0]
    return torch.nonzero((prob == pooled) & (prob > threshold))


def match_counts(pred: np.ndarray, truth: np.ndarray, within: float = MATCH_M) -> tuple[int, int, int]:
    """``(tp, fp, fn)`` of ``[N, 2]`` predicted and ``[M, 2]`` true centres (metres),
    matched greedily by distance, nearest pair first, within ``within``."""
    if len(pred) == 0 or len(truth) == 0:
        return 0, len(pred), len(truth)
    d = np.linalg.norm(pred[:, None, :] - truth[None, :, :], axis=-1)
    used_p, used_t, tp = set(), set(), 0
    for flat in np.argsort(d, axis=None, kind="stable"):
        i, j = divmod(int(flat), d.shape[1])
        if d[i, j] > within:
            break
        if i not in used_p and j not in used_t:
            used_p.add(i)
            used_t.add(j)
            tp += 1
    return tp, len(pred) - tp, len(truth) - tp


class CentreNetBackend:
    def __init__(self, context: BackendContext) -> None:
        unknown = sorted(set(context.options) - set(DEFAULTS))
        if unknown:
            raise ValueError(f"unknown option {unknown[0]!r} (known: {', '.join(DEFAULTS)})")
        self.opts = {**DEFAULTS, **context.options}
        self.seed = context.seed
        self.run_dir = context.run_dir
        self.grid = Grid(float(self.opts["range_m"]), float(self.opts["resolution"]))
        self._datasets: dict[str, KittiDataset] = {}
        self._frames: dict[str, tuple[np.ndarray, np.ndarray]] = {}

    # -- frames -----------------------------------------------------------------------

    def frame(self, ref: FrameRef) -> tuple[np.ndarray, np.ndarray]:
        """``(bev [3, H, W], vehicle centres [K, 2] metres)``; centres empty if unlabeled."""
        if ref.key not in self._frames:
            ds = self._datasets.get(ref.path)
            if ds is None:
                ds = self._datasets[ref.path] = KittiDataset(ref.path, require_labels=False)
            fid = ref.key.rsplit("/", 1)[-1]
            centres = np.zeros((0, 2))
            if ds.has_labels(fid):
                boxes, names, _ = ds.labels(fid)
                keep = np.array([n != "DontCare" for n in names], dtype=bool) & np.isfinite(boxes).all(axis=1)
                centres = boxes[keep, :2]
            self._frames[ref.key] = (encode(ds.points(fid), self.grid), centres)
        return self._frames[ref.key]

    def _model(self) -> CentreNet:
        return CentreNet(width=int(self.opts["width"]), heads=int(self.opts["heads"]))

    def _load(self, checkpoint: Path) -> CentreNet:
        model = self._model()
        model.load_state_dict(torch.load(checkpoint, map_location="cpu", weights_only=True))
        return model

    # -- the Backend protocol ---------------------------------------------------------

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        frames = [self.frame(f) for f in labeled]
        bev = torch.from_numpy(np.stack([b for b, _ in frames]))
        target = torch.from_numpy(np.stack([heatmap(c, self.grid) for _, c in frames]))[:, None]
        pick = numpy_rng(self.seed, "centrenet", "batches", round_index)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(derive_seed(self.seed, "centrenet", "init", round_index))
            model = self._model() if init_checkpoint is None else self._load(init_checkpoint)
            model.train()
            opt = torch.optim.Adam(model.parameters(), lr=float(self.opts["lr"]))
            pos_weight = torch.tensor(20.0)
            for _ in range(int(self.opts["steps"])):
                idx = torch.from_numpy(pick.choice(len(frames), min(int(self.opts["batch"]), len(frames)),
                                                   replace=False))
                logits, _ = model(bev[idx])
                loss = F.binary_cross_entropy_with_logits(
                    logits, target[idx].expand_as(logits), pos_weight=pos_weight)
                opt.zero_grad()
                loss.backward()
                opt.step()
        self.run_dir.mkdir(parents=True, exist_ok=True)
        path = self.run_dir / f"centrenet_round_{round_index:03d}.pt"
        torch.save(model.state_dict(), path)
        return path

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int:
        """Every round trains ``steps`` optimiser steps, whatever the labeled set."""
        return int(self.opts["steps"])

    @torch.no_grad()
    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        model = self._load(checkpoint)
        rows = []
        for ref in frames:
            bev = torch.from_numpy(self.frame(ref)[0])[None]
            model.eval()
            plain_logits, feature = model(bev)
            plain = torch.sigmoid(plain_logits[0]).mean(dim=0)  # [H, W], heads averaged
            model.train()  # dropout on: the MC passes
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(derive_seed(self.seed, "centrenet", "mc", Path(checkpoint).name, ref.key))
                samples = torch.cat([torch.sigmoid(model(bev)[0][0]) for _ in range(int(self.opts["mc_samples"]))])
            mean = samples.mean(dim=0)
            total = binary_entropy(mean)
            rows.append({
                "frame_id": ref.id,
                "se": top_mean(total),
                "mi": top_mean(total - binary_entropy(samples).mean(dim=0)),
                "softmax_entropy": top_mean(binary_entropy(plain)),
                "n_detections": len(peaks(plain)),
                "feature": feature[0].numpy().astype(np.float32),
            })
        return pd.DataFrame(rows)

    @torch.no_grad()
    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        model = self._load(checkpoint).eval()
        tp = fp = fn = 0
        for ref in frames:
            bev, truth = self.frame(ref)
            prob = torch.sigmoid(model(torch.from_numpy(bev)[None])[0][0]).mean(dim=0)
            cells = peaks(prob).numpy()
            pred = self.grid.centre_of(cells[:, 0], cells[:, 1]) if len(cells) else np.zeros((0, 2))
            a, b, c = match_counts(pred, truth)
            tp, fp, fn = tp + a, fp + b, fn + c
        precision = tp / (tp + fp) if tp + fp else float("nan")
        recall = tp / (tp + fn) if tp + fn else float("nan")
        f1 = 2 * tp / (2 * tp + fp + fn) if tp + fp + fn else float("nan")
        return Evaluation({"f1_centre@2m": f1, "precision_centre@2m": precision, "recall_centre@2m": recall})


def make_backend(context: BackendContext) -> CentreNetBackend:
    """The ``centrenet`` entry point of ``alwork.backends``."""
    return CentreNetBackend(context)
