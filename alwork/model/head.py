"""The ROI head (paper Sec. III-B / IV): three FC layers, each followed by dropout, then
a 2-way class score, 24 corner offsets and, for the aleatoric variants, 24 log variances.

    roi features [R, C, S, S] -> flatten -> fc1 -> ReLU        = h1 [R, F]   (embed)
    h1 -> dropout -> fc2 -> ReLU -> dropout -> fc3 -> ReLU -> dropout -> cls [R, 2]
                                                                        offsets [R, 24]
                                                                        log_var [R, 24]

The head holds the model's only dropout, so everything up to ``h1`` is the same in every
MC-dropout pass: :meth:`Head.embed` runs once, :meth:`Head.sample` applies N sets of masks
to that one ``h1`` in batched matmuls. Dropout is inverted (kept units scaled by
``1 / (1 - p)``), so the deterministic eval pass is the masks' expectation.
Masks are 0/1 keep-masks; they are drawn from a caller's ``torch.Generator``, never from
the global random state.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

HeadOutput = tuple[Tensor, Tensor, Tensor | None]  # cls logits, offsets, log_var


class Head(nn.Module):
    """ROI head over ``in_features = C * S * S`` pooled values."""

    def __init__(
        self,
        in_features: int,
        width: int,
        dropout: float,
        aleatoric: bool,
        log_var_clamp: tuple[float, float],
    ) -> None:
        super().__init__()
        self.fc1 = nn.Linear(in_features, width)
        self.fc2 = nn.Linear(width, width)
        self.fc3 = nn.Linear(width, width)
        self.cls = nn.Linear(width, 2)
        self.reg = nn.Linear(width, 24)
        self.log_var = nn.Linear(width, 24) if aleatoric else None
        self.p = dropout
        self.log_var_clamp = log_var_clamp

    @property
    def width(self) -> int:
        return self.fc1.out_features

    def embed(self, roi_features: Tensor) -> Tensor:
        """``[R, C, S, S]`` -> ``h1 [R, F]``: ReLU(fc1), the last value before any dropout."""
        return F.relu(self.fc1(roi_features.flatten(1)))

    def draw_masks(
        self, shape: tuple[int, ...], generator: torch.Generator, device: torch.device,
        p: float | None = None,
    ) -> tuple[Tensor, Tensor, Tensor]:
        """Three keep-masks of ``shape`` (last dim F), 1 with probability ``1 - p``
        (``p`` None: the head's rate).

        Drawn on the generator's device and then moved, so a CPU generator serves any device.
        """
        rate = self.p if p is None else p
        masks = []
        for _ in range(3):
            u = torch.rand(shape, generator=generator, device=generator.device)
            masks.append((u >= rate).to(device=device, dtype=torch.float32))
        return masks[0], masks[1], masks[2]

    def _tail(self, h1: Tensor, masks: tuple[Tensor, Tensor, Tensor] | None,
              p: float | None = None) -> HeadOutput:
        """The layers after ``h1``; ``masks`` broadcast against ``h1`` (None: no dropout),
        kept units scaled by ``1 / (1 - p)`` (``p`` None: the head's rate)."""
        scale = 1.0 / (1.0 - (self.p if p is None else p))

        def drop(x: Tensor, i: int) -> Tensor:
            return x if masks is None else x * (masks[i].to(x.dtype) * scale)

        x = drop(h1, 0)
        x = drop(F.relu(self.fc2(x)), 1)
        x = drop(F.relu(self.fc3(x)), 2)
        log_var = None
        if self.log_var is not None:
            log_var = self.log_var(x).clamp(*self.log_var_clamp)
        return self.cls(x), self.reg(x), log_var

    def forward(
        self,
        h1: Tensor,
        masks: tuple[Tensor, Tensor, Tensor] | None = None,
        generator: torch.Generator | None = None,
    ) -> HeadOutput:
        """One pass on ``h1 [R, F]`` -> ``(cls [R, 2], offsets [R, 24], log_var [R, 24] | None)``.

        Eval mode: deterministic, unless ``masks`` (three ``[R, F]`` keep-masks) are given.
        Train mode: standard dropout with masks from ``generator`` (or the given ``masks``).
        """
        if masks is None and self.training and self.p > 0:
            if generator is None:
                raise ValueError("Head.forward: training with dropout needs a torch.Generator")
            masks = self.draw_masks(tuple(h1.shape), generator, h1.device)
        return self._tail(h1, masks)

    def _tail_pruned(self, h1: Tensor, masks: tuple[Tensor, Tensor, Tensor],
                     p: float | None = None) -> HeadOutput:
        """:meth:`_tail` for masks ``[N, 1, F]`` shared by every row, pass by pass on the
        kept units only: a dropped input unit adds nothing to the next layer, and a unit
        dropped after a layer need not be computed, so fc2 and fc3 shrink to the
        ``k_in x k_out`` blocks of kept units (about a quarter of their multiply-adds at
        p = 0.5). The same sums as the dense path, over fewer zero terms.

        At R ~ 100 rows each pass's matmuls take a fraction of a millisecond, so the
        per-pass small operations cost as much as the arithmetic; they are cut to the
        gathers and three addmm: the dropout scale is folded into the weights once
        (``W (s x) = (s W) x``, and ReLU commutes with ``s > 0``), the kept units of all
        passes come from one ``nonzero`` per layer, and the three output layers are one
        matrix."""
        scale = 1.0 / (1.0 - (self.p if p is None else p))
        kept = []
        for m in masks:
            m = m[:, 0]  # [N, F]
            units = torch.nonzero(m)[:, 1].contiguous()  # row-major: pass by pass, ascending
            kept.append(units.split(torch.count_nonzero(m, dim=1).tolist()))
        outputs = [self.cls, self.reg] + ([self.log_var] if self.log_var is not None else [])
        w2, w3 = self.fc2.weight * scale, self.fc3.weight * scale
        w_out = torch.cat([o.weight for o in outputs]) * scale  # [2 + 24 (+ 24), F]
        b_out = torch.cat([o.bias for o in outputs])
        passes = []
        for k1, k2, k3 in zip(*kept):
            x = h1.index_select(1, k1)
            x = torch.addmm(self.fc2.bias.index_select(0, k2), x,
                            w2.index_select(0, k2).index_select(1, k1).t()).relu_()
            x = torch.addmm(self.fc3.bias.index_select(0, k3), x,
                            w3.index_select(0, k3).index_select(1, k2).t()).relu_()
            passes.append(torch.addmm(b_out, x, w_out.index_select(1, k3).t()))
        cls, reg, *log_var = torch.stack(passes).split([o.out_features for o in outputs], dim=-1)
        return cls, reg, log_var[0].clamp(*self.log_var_clamp) if log_var else None

    def sample(
        self,
        h1: Tensor,
        n: int | None = None,
        generator: torch.Generator | None = None,
        masks: tuple[Tensor, Tensor, Tensor] | None = None,
        pruned: bool | None = None,
        p: float | None = None,
    ) -> HeadOutput:
        """N MC-dropout passes on one ``h1 [R, F]``, batched, whatever the module's mode.

        Give either ``masks`` (three ``[N, R, F]`` keep-masks, or ``[N, 1, F]``: one mask
        per pass shared by every row) or ``n`` and a ``generator``.
        Returns ``(cls [N, R, 2], offsets [N, R, 24], log_var [N, R, 24] | None)``.

        ``pruned`` (shared masks only): compute each pass on its kept units
        (:meth:`_tail_pruned`); None takes it except on a CUDA device, where one batched
        matmul beats 3N small ones (on the CPU it is ~1.4x cheaper). ``p``: the dropout
        rate the masks were drawn at (None: the head's own), which sets their scale.
        """
        if masks is None:
            if n is None or generator is None:
                raise ValueError("Head.sample: give masks, or n and a generator")
            masks = self.draw_masks((n, *h1.shape), generator, h1.device, p)
        else:
            if len(masks) != 3 or any(
                m.dim() != 3 or m.shape[2] != h1.shape[1] or m.shape[1] not in (1, h1.shape[0]) for m in masks
            ):
                raise ValueError(
                    f"Head.sample: masks must be three [N, {h1.shape[0]} or 1, {h1.shape[1]}] tensors"
                )
        shared = all(m.shape[1] == 1 for m in masks)
        if pruned is None:
            pruned = shared and h1.device.type != "cuda" and h1.shape[0] > 1
        if pruned:
            if not shared:
                raise ValueError("Head.sample: pruned passes need masks shared by every row ([N, 1, F])")
            return self._tail_pruned(h1, masks, p)
        return self._tail(h1, masks, p)
