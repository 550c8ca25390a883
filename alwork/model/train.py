"""Training loop: seeded, resumable, stops cleanly on a NaN loss.

Every random choice of step ``s`` (batch order, flips, anchor and ROI sampling, dropout)
comes from streams derived from ``(seed, "train", ...)``, so the same config and seed give
the same weights on the same machine, and a resumed run continues exactly where the
interrupted one would have gone.

Devices: the model trains on ``device`` (the CPU by default). The random streams stay CPU
generators whose draws are moved to the device, so a GPU sees the same batches, samples
and masks as the CPU; its weights differ only by float rounding. The device and autocast
are kept out of the checkpoint's config (:func:`resolved_config`): where a model trained
is no reason to refuse resuming it elsewhere. Checkpoints hold CPU tensors, so they load
on any machine; the payload's ``runtime`` records where they were trained.
"""

from __future__ import annotations

import contextlib
import math
import time
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np
import torch

from alwork.data.bev import BevGrid
from alwork.model.checkpoint import first_difference, load_checkpoint, save_checkpoint
from alwork.model.members import first_member
from alwork.config.load import check_range
from alwork.errors import AlworkError
from alwork.model import Detector, ModelConfig
from alwork.data.samples import LabelRules, Sample
from alwork.seeding import derive_seed, numpy_rng, torch_generator


@dataclass(frozen=True)
class TrainConfig:
    """Optimiser and schedule. Adam with L2 weight decay, as in the paper (Sec. IV-D)."""

    steps: int = 2000
    batch_size: int = 2
    lr: float = 1e-4
    weight_decay: float = 1e-4
    grad_clip: float = 10.0
    # Step decay: after lr_drop_at x steps the rate is multiplied by lr_drop_factor, which
    # tightens box regression at the end of a short CPU schedule.
    lr_drop_at: float = 0.75  # a fraction of the steps; 1.0 never drops
    lr_drop_factor: float = 0.1
    flip_y: bool = True  # mirror y -> -y; only used on grids symmetric about y = 0
    checkpoint_every: int = 250
    # Adam's update in one fused kernel per step (torch's fused=True; ~5x cheaper on CPU than
    # the per-parameter loop, same update up to float rounding, ~1e-8); false: the loop.
    fused_adam: bool = True

    def __post_init__(self) -> None:
        for name in ("steps", "batch_size", "checkpoint_every"):
            check_range("train", self, name, 1)
        for name in ("lr", "grad_clip"):
            check_range("train", self, name, 0, lo_open=True)
        check_range("train", self, "weight_decay", 0)
        check_range("train", self, "lr_drop_at", 0, 1)
        check_range("train", self, "lr_drop_factor", 0, 1, lo_open=True)


class TrainingDiverged(AlworkError):
    """A non-finite loss; the last good checkpoint is kept."""


def build_detector(model_cfg: ModelConfig, grid: BevGrid, seed: int) -> Detector:
    """A detector whose initial weights depend only on ``seed``.

    ``fork_rng`` keeps torch's global generator untouched for the caller.
    """
    with torch.random.fork_rng(devices=[]):
        torch.manual_seed(derive_seed(seed, "init"))
        return Detector(model_cfg, grid)


def make_optimizer(model: torch.nn.Module, cfg: TrainConfig) -> torch.optim.Adam:
    """The paper's Adam with L2 weight decay; fused into one kernel when ``cfg.fused_adam``."""
    extra = {"fused": True} if cfg.fused_adam else {}
    return torch.optim.Adam(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay, **extra)


def model_dict(model: ModelConfig) -> dict[str, Any]:
    """``asdict(model)`` without ``heads`` when it is 1: a single head is every detector
    trained before ensembles existed, whose config hashes and keys must not move."""
    out = asdict(model)
    if out["heads"] == 1:
        del out["heads"]
    return out


def resolved_config(
    grid: BevGrid, model: ModelConfig, train: TrainConfig, labels: LabelRules, seed: int
) -> dict[str, Any]:
    """The part of an experiment config that determines the trained weights.

    ``[runtime]`` (device, autocast) is left out on purpose: a resumed or fine-tuned
    model must not be refused because it now runs on another device.
    """
    return {
        "seed": seed,
        "grid": asdict(grid),
        "model": model_dict(model),
        "train": asdict(train),
        "labels": asdict(labels),
    }


# Settings a stored config may lack, at the value that reproduces how such a config was
# trained where that differs from the default (a config that does not name the faster
# paths was trained without them).
LEGACY_VALUES: dict[str, dict[str, Any]] = {
    "model": {"roi_align": "grid_sample", "channels_last": False},
    "train": {"fused_adam": False},
}


def with_legacy_values(stored: dict[str, Any]) -> dict[str, Any]:
    """``stored`` (a config dict by section) with the :data:`LEGACY_VALUES` it lacks."""
    out = dict(stored)
    for section, values in LEGACY_VALUES.items():
        if isinstance(out.get(section), dict):
            out[section] = {**values, **out[section]}
    return out


def _with_new_keys(stored: dict[str, Any], current: dict[str, Any]) -> dict[str, Any]:
    """``stored`` with the settings added to alwork since it was written taken at the values
    that reproduce what the older code did (so its checkpoints still resume)."""
    defaults = resolved_config(BevGrid(), ModelConfig(), TrainConfig(), LabelRules(), 0)
    out = with_legacy_values(stored)
    for section, values in defaults.items():
        if isinstance(values, dict) and isinstance(out.get(section), dict):
            out[section] = {**{k: v for k, v in values.items() if k not in out[section]}, **out[section]}
    return out


def _stream(n: int, start: int, count: int, seed: int, purpose: str) -> list[int]:
    """Positions ``start .. start + count - 1`` of an endless sequence of seeded
    permutations of ``range(n)`` (one permutation per epoch)."""
    out = []
    for pos in range(start, start + count):
        epoch, offset = divmod(pos, n)
        out.append(int(numpy_rng(seed, "train", purpose, epoch).permutation(n)[offset]))
    return out


def batch_indices(n_samples: int, batch_size: int, step: int, seed: int) -> np.ndarray:
    """Indices of step ``step``'s batch: epochs are fresh seeded permutations, concatenated."""
    return np.asarray(_stream(n_samples, step * batch_size, batch_size, seed, "epoch"))


class Mix(NamedTuple):
    """Batches drawn from two sets: the first ``n_initial`` samples (the initial labeled
    set) and the rest (frames acquired from the pool), ``target_per_batch`` of those in
    every batch. Each set is its own stream of epochs, so every acquired frame is seen
    once per epoch of acquired frames, whatever the initial set's size."""

    n_initial: int
    target_per_batch: int


def mixed_batch_indices(n_samples: int, mix: Mix, batch_size: int, step: int, seed: int) -> np.ndarray:
    """Step ``step``'s batch under ``mix``: ``[batch_size]`` indices into the samples,
    the acquired frames first (offset by ``mix.n_initial``)."""
    k, n_target = mix.target_per_batch, n_samples - mix.n_initial
    if not 1 <= k <= batch_size or n_target < 1 or (k < batch_size and mix.n_initial < 1):
        raise AlworkError(
            f"cannot draw {k} of {batch_size} batch slots from {n_target} acquired and "
            f"{mix.n_initial} initial frames"
        )
    target = [mix.n_initial + i for i in _stream(n_target, step * k, k, seed, "target")]
    rest = batch_size - k
    initial = _stream(mix.n_initial, step * rest, rest, seed, "initial") if rest else []
    return np.asarray(target + initial)


def make_batch(
    samples: Sequence[Sample], idx: np.ndarray, flips: np.ndarray
) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Stack BEVs ``[B, C, H, W]`` and target boxes; flipped frames mirror y (W axis)."""
    bevs, targets = [], []
    for i, flip in zip(idx, flips):
        s = samples[int(i)]
        bev, boxes = s.bev, s.targets.copy()
        if flip:
            bev = bev[:, :, ::-1]
            boxes[:, 1] *= -1.0
            boxes[:, 6] *= -1.0
        bevs.append(np.ascontiguousarray(bev))
        targets.append(torch.from_numpy(boxes))
    return torch.from_numpy(np.stack(bevs)), targets


def _on_cpu(state: Any) -> Any:
    """A (nested) state dict with every tensor copied to the CPU; the dicts keep their
    type and a module state's ``_metadata`` (BatchNorm reads its version from it)."""
    if isinstance(state, torch.Tensor):
        return state.cpu()
    if isinstance(state, dict):
        out = type(state)((k, _on_cpu(v)) for k, v in state.items())
        if hasattr(state, "_metadata"):
            out._metadata = state._metadata
        return out
    if isinstance(state, list):
        return [_on_cpu(v) for v in state]
    return state


def autocast_context(device: torch.device, dtype: torch.dtype | None):
    """``torch.autocast`` on ``device`` in ``dtype``, or nothing when ``dtype`` is None."""
    if dtype is None:
        return contextlib.nullcontext()
    return torch.autocast(device_type=device.type, dtype=dtype)


def learning_rate(cfg: TrainConfig, step: int) -> float:
    """The step-decayed learning rate at ``step`` (a pure function of the step: resumable)."""
    return cfg.lr * (cfg.lr_drop_factor if step >= cfg.lr_drop_at * cfg.steps else 1.0)


def _start_from(checkpoint: Path, init_from: Path | None, config: dict[str, Any], model: Detector,
                optim: torch.optim.Optimizer) -> tuple[int, list[dict[str, Any]]]:
    """Load what training starts from into ``model`` and ``optim``: ``checkpoint`` when it
    exists (refused when its config differs from ``config``), else ``init_from``'s weights
    when given; returns ``(first step, loss history so far)``."""
    if checkpoint.exists():
        payload = load_checkpoint(checkpoint)
        payload["config"] = _with_new_keys(payload["config"], config)
        if payload["config"] != config:
            where = first_difference(payload["config"], config)
            raise AlworkError(
                f"{checkpoint}: trained with a different config (first difference: {where}); "
                "use another output path or the original config"
            )
        model.load_state_dict(payload["model_state"])
        optim.load_state_dict(payload["optimizer_state"])
        return payload["step"], payload["history"]
    if init_from is not None:
        model.load_state_dict(load_checkpoint(init_from)["model_state"])
    return 0, []


def _payload_writer(config: dict[str, Any], variant: str, model: Detector, optim: torch.optim.Optimizer,
                    history: list[dict[str, Any]], n_frames: int, device: torch.device,
                    autocast: torch.dtype | None) -> Callable[[int], dict[str, Any]]:
    """``step -> checkpoint payload`` of the live ``model``, ``optim`` and ``history``."""
    # Off the CPU, checkpoints hold CPU copies, so any machine loads them; on the CPU the
    # live states are written, without a copy.
    portable = (lambda state: state) if device.type == "cpu" else _on_cpu
    autocast_name = "none" if autocast is None else str(autocast).removeprefix("torch.")

    def payload_at(step: int) -> dict[str, Any]:
        return {
            "config": config,
            "variant": variant,
            "step": step,
            "model_state": portable(model.state_dict()),
            "optimizer_state": portable(optim.state_dict()),
            "history": history,
            "n_train_frames": n_frames,
            # Where it trained: provenance only, not compared on resume (module docstring).
            "runtime": {"device": device.type, "autocast": autocast_name},
        }

    return payload_at


def _step_batch(samples: Sequence[Sample], grid: BevGrid, train_cfg: TrainConfig, mix: Mix | None, seed: int,
                step: int, device: torch.device) -> tuple[torch.Tensor, list[torch.Tensor]]:
    """Step ``step``'s batch on ``device``: BEV ``[B, C, H, W]`` and one target tensor per
    frame, drawn by :func:`batch_indices` (or :func:`mixed_batch_indices` with ``mix``) and
    flipped across y where the seeded coin says so and the grid is symmetric in y."""
    if mix is None:
        idx = batch_indices(len(samples), train_cfg.batch_size, step, seed)
    else:
        idx = mixed_batch_indices(len(samples), mix, train_cfg.batch_size, step, seed)
    can_flip = train_cfg.flip_y and math.isclose(grid.y_range[0], -grid.y_range[1])
    flips = numpy_rng(seed, "train", "flip", step).random(len(idx)) < 0.5
    flips &= can_flip
    bev, targets = make_batch(samples, idx, flips)
    return bev.to(device), [t.to(device) for t in targets]


def _optimise(model: Detector, optim: torch.optim.Optimizer, train_cfg: TrainConfig,
              batch: tuple[torch.Tensor, list[torch.Tensor]], seed: int, step: int, device: torch.device,
              autocast: torch.dtype | None, checkpoint: Path) -> dict[str, float]:
    """One optimiser step on ``batch``; the step's loss terms by name. A non-finite total
    raises :class:`TrainingDiverged` before the weights change."""
    bev, targets = batch
    for group in optim.param_groups:
        group["lr"] = learning_rate(train_cfg, step)
    with autocast_context(device, autocast):
        losses = model(bev, targets, torch_generator(seed, "train", "step", step))
    total = losses["total"]
    # The step's loss values in one transfer (a GPU waits once per step, not per term).
    values = dict(zip(losses, torch.stack([v.detach().float() for v in losses.values()]).tolist()))
    if not math.isfinite(values["total"]):
        raise TrainingDiverged(
            f"non-finite loss at step {step} "
            f"({', '.join(f'{k}={v:.4g}' for k, v in values.items())}); "
            f"last good checkpoint kept at {checkpoint}"
        )
    optim.zero_grad(set_to_none=True)
    total.backward()
    torch.nn.utils.clip_grad_norm_(model.parameters(), train_cfg.grad_clip)
    optim.step()
    return values


def train(
    samples: Sequence[Sample],
    grid: BevGrid,
    model_cfg: ModelConfig,
    train_cfg: TrainConfig,
    labels: LabelRules,
    seed: int,
    checkpoint: Path,
    init_from: Path | None = None,
    progress: Callable[..., None] | None = None,
    mix: Mix | None = None,
    device: torch.device | str | None = None,
    autocast: torch.dtype | None = None,
) -> dict[str, Any]:
    """Train (or resume training) and write ``checkpoint``; returns the final payload.

    Batches are drawn uniformly from ``samples``, or by ``mix`` when given. The model
    trains on ``device`` (None: the CPU); ``autocast`` (e.g. ``torch.bfloat16``, None:
    float32) runs each step's forward under :func:`autocast_context` (the caller decides
    where it applies: :meth:`alwork.config.settings.RuntimeSettings.autocast_dtype`).

    If ``checkpoint`` exists it is resumed, provided its config matches; otherwise the
    weights start from ``init_from`` (fine-tuning) or from the seeded initialisation.
    ``progress(n, info)`` is called once per step.
    """
    if not samples:
        raise AlworkError("no training frames: the labeled set is empty")
    config = resolved_config(grid, model_cfg, train_cfg, labels, seed)
    if mix is not None:
        config["mix"] = mix._asdict()
    device = torch.device("cpu" if device is None else device)
    # On the device before the optimiser is built, so that its state lives where the weights do.
    model = build_detector(model_cfg, grid, seed).to(device)
    optim = make_optimizer(model, train_cfg)
    start, history = _start_from(checkpoint, init_from, config, model, optim)
    payload_at = _payload_writer(config, model_cfg.variant, model, optim, history, len(samples), device, autocast)

    model.train()
    t0 = time.perf_counter()
    for step in range(start, train_cfg.steps):
        batch = _step_batch(samples, grid, train_cfg, mix, seed, step, device)
        values = _optimise(model, optim, train_cfg, batch, seed, step, device, autocast, checkpoint)
        history.append({k: round(v, 6) for k, v in values.items()} | {"step": step})
        done = step + 1
        if done % train_cfg.checkpoint_every == 0 or done == train_cfg.steps:
            save_checkpoint(checkpoint, payload_at(done))
        if progress is not None:
            progress(1, f"loss {values['total']:.3f} (cls {values['head_cls']:.3f})")
    if start >= train_cfg.steps and not checkpoint.exists():
        save_checkpoint(checkpoint, payload_at(train_cfg.steps))
    payload = payload_at(max(start, train_cfg.steps))
    payload["train_seconds"] = time.perf_counter() - t0
    return payload


def load_detector(path: Path, device: torch.device | str | None = None) -> tuple[Detector, dict[str, Any]]:
    """Rebuild the detector a checkpoint describes, in eval mode, on ``device`` (None: the
    CPU); a checkpoint written on any device loads (it is read onto the CPU first). A deep
    ensemble's manifest (:mod:`alwork.model.members`) loads its member 0, after verifying
    every member: the detector a round evaluates."""
    from alwork.config.load import from_dict

    payload = load_checkpoint(first_member(path))
    cfg = payload["config"]
    grid = from_dict(BevGrid, cfg["grid"], "grid")
    model_cfg = from_dict(ModelConfig, cfg["model"], "model")
    model = Detector(model_cfg, grid)
    model.load_state_dict(payload["model_state"])
    model.to("cpu" if device is None else device).eval()
    return model, payload
