"""What a config will allocate, checked against the machine before any work.

Every value of a config can be in range and the whole still not fit: a million MC
samples, a 1 cm grid, a batch of thousands. torch then fails inside its allocator, after
the data are simulated and the database changed. :func:`check_fits` estimates the peak
memory of the two big stages from the config alone and refuses, in one line naming the
settings that drive it, a config whose estimate exceeds the memory of the device it runs
on. The estimates count the large float32 tensors only (the BEV input,
four tensors per backbone stage, the MC head's hidden layers), not torch's workspaces or
the libraries: a config they refuse cannot fit, one they pass can still be tight.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

from alwork.errors import ConfigError

FLOAT = 4  # bytes of a float32
GIB = 1024**3


@dataclass(frozen=True)
class Footprint:
    """Estimated peak bytes of one stage, and the settings that drive it (for the message)."""

    stage: str
    bytes: float
    drivers: str


def _backbone_bytes(settings, frames: int) -> float:
    """BEV input ``[C, H, W]`` and every backbone activation of ``frames`` frames, kept
    for the backward pass (about four tensors a stage: conv, norm, activation, residual)."""
    g, m = settings.grid, settings.model
    cells = g.height * g.width
    total = (g.height_slices + 2) * cells
    stride = m.stem_stride
    for base, s in zip(m.base_widths, m.block_strides):
        stride *= s
        total += 4 * max(1, int(base * m.width_multiplier)) * cells / stride**2
    return FLOAT * frames * total


def scoring_footprint(settings) -> Footprint:
    """A scoring batch: the backbone of ``scoring.batch_size`` frames, then per frame the
    MC head's ``[N, R, fc_width]`` hidden layers (two) and ``[N, R, 50]`` outputs."""
    sc, m = settings.scoring, settings.model
    head = FLOAT * sc.mc_samples * m.rpn_post_nms_top_n_test * (2 * m.fc_width + 50)
    kept = FLOAT * sc.batch_size * sc.mc_samples * m.rpn_post_nms_top_n_test * 26  # probs, corners
    return Footprint("MC scoring", _backbone_bytes(settings, sc.batch_size) + 2 * head + kept,
                     f"scoring.mc_samples {sc.mc_samples} x model.rpn_post_nms_top_n_test "
                     f"{m.rpn_post_nms_top_n_test} x model.fc_width {m.fc_width}, scoring.batch_size "
                     f"{sc.batch_size} frames of {settings.grid.height} x {settings.grid.width} cells")


def training_footprint(settings) -> Footprint:
    """A training step: activations and their gradients for ``train.batch_size`` frames."""
    b = settings.train.batch_size
    return Footprint("training", 2 * _backbone_bytes(settings, b),
                     f"train.batch_size {b} frames of {settings.grid.height} x {settings.grid.width} "
                     f"cells (grid.resolution {settings.grid.resolution})")


def device_memory(device: str = "cpu") -> float:
    """Bytes of memory on ``device``: the GPU's total, else this machine's physical memory."""
    if device.startswith("cuda"):
        import torch

        return float(torch.cuda.get_device_properties(torch.device(device)).total_memory)
    return float(os.sysconf("SC_PAGE_SIZE") * os.sysconf("SC_PHYS_PAGES"))


def check_fits(settings, device: str = "cpu", where: str = "config") -> None:
    """Refuse ``settings`` (one :class:`ConfigError`) when a stage's estimated peak exceeds
    the memory of ``device``; called before anything is written."""
    limit = device_memory(device)
    for fp in (scoring_footprint(settings), training_footprint(settings)):
        if fp.bytes > limit:
            raise ConfigError(
                f"{where}: {fp.stage} would need about {fp.bytes / GIB:,.0f} GiB ({fp.drivers}), "
                f"more than the {limit / GIB:,.0f} GiB of memory on {device}; lower one of them"
            )
