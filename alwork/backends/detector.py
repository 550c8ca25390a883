"""The detector side of a round: train, MC-score and evaluate frames named by the pool.

:class:`DetectorBackend` implements :class:`alwork.pool.Backend` with the real model. A
frame's ``path`` is the KITTI split folder that holds it and its ``key`` ends in the frame
id (``"pool_urban/000012"``). Encoded frames are cached in memory for the life of the
backend, since a study scores the same pool every round. Scores and evaluations go
through :class:`alwork.memo.Memo` under the runs root (``run_dir``'s parent), so the runs
of one seed compute round 0's evaluation and round 1's pool scores once between them.

The backend runs on one device: ``settings.runtime.device`` unless ``device`` overrides it
(the command line's ``--device``). It is resolved when first needed (a backend that only
reads frames needs none); the commands resolve it before they start, so a missing GPU is
refused before anything runs. Training uses ``settings.runtime.autocast`` there.
"""

from __future__ import annotations

from dataclasses import asdict, replace
from functools import cached_property
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from alwork.data.dataset import KittiDataset
from alwork.eval.metrics import FrameResult, table_i
from alwork.eval.run import frame_counts, frame_results, headline, predict
from alwork.uncertainty.mc import as_detections, mc_over_samples
from alwork.memo import Memo
from alwork.pool.backend import Evaluation
from alwork.pool.store import FrameRef
from alwork.data.samples import Sample, load_sample
from alwork.uncertainty.frame_scores import cluster_score, frame_scores
from alwork.uncertainty.estimators import UncertaintyConfig, model_config
from alwork.uncertainty.mc import LOW_FLOOR
from alwork.uncertainty.ensemble import Clusters
from alwork.uncertainty.sampling import clusters_over_samples, fused_clusters, member_detections
from alwork.seeding import derive_seed
from alwork.config.settings import Settings
from alwork.model.members import is_manifest, member_path, member_paths, save_manifest
from alwork.model.train import Mix, load_detector, train


def member_seed(seed: int, member: int, round_index: int) -> int:
    """The training seed of a deep ensemble's ``member`` in round ``round_index``: member 0
    has the single detector's (``(seed, "round", r)``), so a one-member round is today's."""
    if member == 0:
        return derive_seed(seed, "round", round_index)
    return derive_seed(seed, "member", member, "round", round_index)


def frame_id_of(ref: FrameRef) -> str:
    """The data-set frame id inside a pool key (``"pool_urban/000012"`` -> ``"000012"``)."""
    return ref.key.rsplit("/", 1)[-1]


class DetectorBackend:
    """Train / score / evaluate with the detector of ``settings``; checkpoints under ``run_dir``."""

    def __init__(self, settings: Settings, run_dir: Path, progress=None, device: str | None = None) -> None:
        self.settings = settings
        self.run_dir = Path(run_dir)
        self.runtime = settings.runtime if device is None else replace(settings.runtime, device=device)
        self._device_source = "runtime.device" if device is None else "--device"
        self.progress = progress  # progress(stage, total) -> advance callable, or None
        self._datasets: dict[str, KittiDataset] = {}
        self._samples: dict[tuple[str, str], Sample] = {}
        self._model: tuple[str, list] | None = None
        self.memo = Memo(self.run_dir.parent / "_memo")

    # ---- frames ---------------------------------------------------------------------

    def samples(self, frames: list[FrameRef]) -> list[Sample]:
        """Encoded frames in the order given (cached), labeled from each frame's
        ``label_path`` where it has one."""
        s = self.settings
        out = []
        for ref in frames:
            # A frame's labels are its label_path (a copy of people's labels once imported:
            # a correction is a new file, so a new cache entry).
            k = (ref.path, frame_id_of(ref), ref.label_path)
            if k not in self._samples:
                ds = self._datasets.get(ref.path)
                if ds is None:
                    ds = self._datasets[ref.path] = KittiDataset(ref.path, require_labels=False)
                self._samples[k] = load_sample(ds, k[1], s.grid, s.labels, ref.label_path)
            out.append(self._samples[k])
        return out

    @cached_property
    def device(self) -> torch.device:
        """Where this backend trains and scores (see the module docstring)."""
        return self.runtime.torch_device(self._device_source)

    def _detector(self, checkpoint: Path):
        """The checkpoint's detector (a deep ensemble's member 0: :func:`load_detector`)."""
        return self._members(checkpoint)[0]

    def _members(self, checkpoint: Path) -> list:
        """Every detector the checkpoint holds: one, or a deep ensemble's K members in
        member order (each verified against the manifest)."""
        key = str(Path(checkpoint).resolve())
        if self._model is None or self._model[0] != key:
            paths = member_paths(checkpoint) if is_manifest(checkpoint) else [Path(checkpoint)]
            self._model = (key, [load_detector(p, self.device)[0] for p in paths])
        return self._model[1]

    def _advance(self, stage: str, total: int):
        if self.progress is None:
            return None
        return self.progress(stage, total)

    # ---- the Backend protocol -------------------------------------------------------

    def train(self, labeled: list[FrameRef], init_checkpoint: Path | None, round_index: int) -> Path:
        """Round 0 trains from scratch for ``train.steps`` on the initial labeled set; a
        later round trains by the ``[al]`` rule (:class:`alwork.config.settings.ALSettings`)
        from ``init_checkpoint`` (at ``al.finetune_lr``), or from scratch when None (at
        ``train.lr``).

        A deep ensemble (``[uncertainty] estimator = "deep_ensemble"``) trains its K
        members here one after the other, each for those steps: member 0 from the seed
        stream and with the checkpoint of the single detector, member k >= 1 from its own
        seed (:func:`member_seed`), each later round's member k from ``init_checkpoint``'s
        member k; the returned path is their manifest (:mod:`alwork.model.members`)."""
        s = self.settings
        ckpt = self.run_dir / f"round_{round_index:03d}.pt"
        cfg, mix, ordered = s.train, None, labeled
        if round_index > 0:
            initial = [f for f in labeled if f.labeled_round == 0]
            acquired = [f for f in labeled if f.labeled_round != 0]
            steps = self._member_steps(labeled, round_index, init_checkpoint is not None)
            lr = s.al.finetune_lr if init_checkpoint is not None else s.train.lr
            cfg = replace(cfg, steps=steps, lr=lr)
            if s.al.epochs > 0 and acquired:
                ordered = initial + acquired
                mix = Mix(len(initial), s.al.target_per_batch(cfg.batch_size, len(initial)))
        samples = self.samples(ordered)
        k = s.uncertainty.n_members
        if k == 1:
            outputs, inits = [ckpt], [init_checkpoint]
        else:
            outputs = [member_path(ckpt, m) for m in range(k)]
            inits = [None] * k if init_checkpoint is None else member_paths(init_checkpoint, k)
        progress = self._advance("train", cfg.steps * k)
        for m, (out, init) in enumerate(zip(outputs, inits)):
            train(samples, s.grid, model_config(s.model, s.uncertainty), cfg, s.labels,
                  member_seed(s.seed, m, round_index), out, init_from=init, progress=progress, mix=mix,
                  device=self.device, autocast=self.runtime.autocast_dtype(self.device))
        if k > 1:
            save_manifest(ckpt, outputs)
        return ckpt

    def planned_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int:
        """Optimiser steps :meth:`train` takes for this labeled set and round, over all of
        a deep ensemble's members."""
        return self._member_steps(labeled, round_index, from_checkpoint) * self.settings.uncertainty.n_members

    def _member_steps(self, labeled: list[FrameRef], round_index: int, from_checkpoint: bool) -> int:
        """Optimiser steps of one detector (one member) in this round."""
        s = self.settings
        if round_index == 0 or (s.al.epochs == 0 and not from_checkpoint):
            return s.train.steps  # the fixed-steps rule retrains from scratch for the full schedule
        n_initial = sum(1 for f in labeled if f.labeled_round == 0)
        return s.al.round_steps(len(labeled) - n_initial, n_initial, s.train.batch_size)

    def _memo_key(self, kind: str, checkpoint: Path, frames: list[FrameRef]) -> str | None:
        """The memo entry of ``kind`` for these frames (see :mod:`alwork.memo`)."""
        s = self.settings
        params = {"seed": s.seed, "grid": asdict(s.grid), "labels": asdict(s.labels),
                  "scoring": asdict(s.scoring)}
        if s.uncertainty != UncertaintyConfig():  # the default keeps the entries stored before it
            params["uncertainty"] = asdict(s.uncertainty)
        runtime = {"device": self.device.type, "autocast": str(self.runtime.autocast_dtype(self.device))}
        return self.memo.key(kind, checkpoint, [(f.path, frame_id_of(f)) for f in frames], params, runtime)

    def score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        """MC-dropout scores of every heuristic per frame, plus pooled backbone features.

        A deep ensemble's ``ens_mi`` / ``ens_entropy`` are its K members' disagreement and
        entropy at their cluster-fused detections (:func:`alwork.uncertainty.sampling.fused_clusters`,
        aggregated by :func:`alwork.uncertainty.frame_scores.cluster_score`); every other
        column is member 0's, as for a single detector."""
        rows = self.memo.get_or_compute(self._memo_key("score", checkpoint, frames),
                                        lambda: self._score(checkpoint, frames))
        return rows.assign(frame_id=[ref.id for ref in frames])

    def _score(self, checkpoint: Path, frames: list[FrameRef]) -> pd.DataFrame:
        s = self.settings.scoring
        model = self._detector(checkpoint)
        samples = self.samples(frames)
        # Detections down to the scoring floor, so that ``prob_floor`` decides which count
        # even below the model's own detection threshold (NMS keeps the same boxes above
        # a floor whatever lower ones join, since a box is only suppressed by higher ones).
        u, seed = self.settings.uncertainty, self.settings.seed
        passes = u.n_passes(s.mc_samples)
        mc = mc_over_samples(model, samples, passes, seed, s.batch_size, score_threshold=s.prob_floor,
                             progress=self._advance("score", len(samples)), design=u)
        members = clusters = [None] * len(mc)
        if len(model.extra_heads):
            members = mc_over_samples(model, samples, passes, seed, s.batch_size,
                                      score_threshold=s.prob_floor, members=True)
        if u.fusion == "cluster":
            clusters = clusters_over_samples(model, samples, passes, seed, u, LOW_FLOOR, s.batch_size)
        deep = [None] * len(mc)
        if len(self._members(checkpoint)) > 1:
            deep = self._deep_clusters(self._members(checkpoint), samples)
        rows = []
        for f, m, c, d in zip(mc, members, clusters, deep):
            row = frame_scores(f, s, m, c)
            if d is not None:
                # The deep ensemble's disagreement, as scripts/uncertainty_estimators.py
                # measures it: the members' cluster-fused detections.
                row["ens_mi"] = cluster_score(d, s, d.mi)
                row["ens_entropy"] = cluster_score(d, s, d.entropy)
            row["feature"] = f.pooled.cpu().numpy().astype(np.float32)
            rows.append(row)
        return pd.DataFrame(rows)

    def _deep_clusters(self, models: list, samples: list[Sample]) -> list[Clusters]:
        """Per frame, the K members' deterministic detections (down to
        :data:`alwork.uncertainty.mc.LOW_FLOOR`) clustered at ``uncertainty.cluster_iou``."""
        bs, iou = self.settings.scoring.batch_size, self.settings.uncertainty.cluster_iou
        out = []
        for start in range(0, len(samples), bs):
            bev = torch.from_numpy(np.stack([x.bev for x in samples[start:start + bs]])).to(self.device)
            out += [fused_clusters(f, iou) for f in member_detections(models, bev, LOW_FLOOR)]
        return out

    def detect(self, checkpoint: Path, frames: list[FrameRef]) -> list[tuple[np.ndarray, np.ndarray]]:
        """The model's boxes per frame, one deterministic pass at its own score threshold:
        ``(boxes[K, 7] LiDAR frame, scores[K])`` (the pre-labels of a labeling bundle)."""
        model = self._detector(checkpoint)
        dets = predict(model, self.samples(frames), progress=self._advance("detect", len(frames)))
        return [(d.boxes, d.scores) for d in dets]

    def evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> Evaluation:
        """Headline metrics on a test split and each frame's counts at 3D IoU 0.5 / 0.7;
        epistemic variants use fused MC detections. A deep ensemble is evaluated by its
        member 0 alone, so that every rule's learning curve measures the same kind of
        detector (one network, trained as a single-model round trains it)."""
        metrics, counts = self.memo.get_or_compute(self._memo_key("evaluate", checkpoint, frames),
                                                   lambda: self._evaluate(checkpoint, split, frames))
        counts = counts.copy()
        counts.insert(0, "frame_id", [frames[i].id for i in counts.pop("frame")])
        return Evaluation(dict(metrics), counts)

    def test_results(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> list[FrameResult]:
        """Each frame's detections (down to probability 0.05, for AP) beside its ground
        truth, as :meth:`evaluate` scores them: fused MC detections for epistemic variants,
        one deterministic pass otherwise."""
        model = self._detector(checkpoint)
        samples = self.samples(frames)
        adv = self._advance(f"eval {split}", len(samples))
        if model.config.epistemic:
            mc = mc_over_samples(model, samples, self.settings.scoring.mc_samples, self.settings.seed,
                                 self.settings.scoring.batch_size, score_threshold=0.05, progress=adv)
            dets = as_detections(mc)
        else:
            dets = predict(model, samples, score_floor=0.05, progress=adv)
        return frame_results(samples, dets)

    def _evaluate(self, checkpoint: Path, split: str, frames: list[FrameRef]) -> tuple[dict, pd.DataFrame]:
        """``(headline metrics, per-frame counts by position in frames)``."""
        results = self.test_results(checkpoint, split, frames)
        threshold = self._detector(checkpoint).config.score_threshold
        counts = frame_counts(results, score_threshold=threshold)
        return headline(table_i(results, score_threshold=threshold)), counts


def make_detector_backend(context) -> DetectorBackend:
    """The ``detector`` entry point of ``alwork.backends``: alwork's own model
    (``context``: :class:`alwork.backends.plugins.BackendContext`; it takes no options)."""
    from alwork.errors import ConfigError

    if context.options:
        raise ConfigError(f"backend.options: the detector backend takes none, got {sorted(context.options)}")
    return DetectorBackend(context.settings, context.run_dir, progress=context.progress, device=context.device)
