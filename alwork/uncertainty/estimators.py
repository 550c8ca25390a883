"""Which epistemic estimator scores a pool, and how (the ``[uncertainty]`` section).

Three estimators of a detector's epistemic uncertainty:

- ``mc_dropout`` (the paper's, the default): N passes of the ROI head with dropout masks.
  Its design is configurable: the test-time ``dropout`` rate (0: the rate the head
  trained with), ``dropout_layers`` (which of the head's three dropouts are sampled, and
  ``rpn``: a channel mask on the RPN head's conv output, so that the proposals
  themselves vary from pass to pass), ``passes`` (0: ``scoring.mc_samples``) and
  ``masks`` (``frame``: one mask per pass shared by all of a frame's proposals;
  ``proposal``: an independent mask per proposal and pass).
- ``multihead``: ``heads`` ROI heads on one backbone and RPN, trained together, each on
  its own ROI sample; their disagreement is the score (about one backbone and K heads).
- ``deep_ensemble``: ``members`` detectors trained from different seeds (K full
  trainings per round, one after the other in the round's process:
  :meth:`alwork.backends.detector.DetectorBackend.train`; their checkpoint is
  :mod:`alwork.model.members`).

``fusion`` says how the samples (passes, heads, members) become detections: ``proposal``
averages each proposal's samples (the passes share the proposals); ``cluster`` runs NMS
per sample and clusters the samples' detections by BEV IoU >= ``cluster_iou``, a sample
without a box in a cluster counting as p = 0 (:func:`alwork.uncertainty.ensemble.cluster_detections`).
``rpn`` in ``dropout_layers`` needs ``cluster``: the passes then share no proposals.

The defaults reproduce the paper's scoring bit for bit.
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from typing import Literal

from alwork.config.load import check_range
from alwork.errors import ConfigError
from alwork.model import ModelConfig

HEAD_LAYERS = ("fc1", "fc2", "fc3")  # the head's dropouts, after ReLU(fc1), ReLU(fc2), ReLU(fc3)
DROPOUT_LAYERS = (*HEAD_LAYERS, "rpn")
ESTIMATORS = ("mc_dropout", "multihead", "deep_ensemble")


@dataclass(frozen=True)
class UncertaintyConfig:
    """The ``[uncertainty]`` section (see the module docstring)."""

    estimator: Literal["mc_dropout", "multihead", "deep_ensemble"] = "mc_dropout"
    dropout: float = 0.0  # test-time rate; 0: the model's own (model.dropout)
    dropout_layers: tuple[str, ...] = HEAD_LAYERS
    passes: int = 0  # 0: scoring.mc_samples
    masks: Literal["frame", "proposal"] = "frame"
    heads: int = 5
    members: int = 3
    fusion: Literal["proposal", "cluster"] = "proposal"
    cluster_iou: float = 0.5

    def __post_init__(self) -> None:
        if self.estimator not in ESTIMATORS:
            raise ConfigError(f"uncertainty.estimator: must be one of {', '.join(map(repr, ESTIMATORS))}, "
                              f"got {self.estimator!r}")
        check_range("uncertainty", self, "dropout", 0, 1, hi_open=True)
        check_range("uncertainty", self, "passes", 0)
        check_range("uncertainty", self, "heads", 2)
        check_range("uncertainty", self, "members", 2)
        check_range("uncertainty", self, "cluster_iou", 0, 1, lo_open=True)
        layers = tuple(self.dropout_layers)
        unknown = [x for x in layers if x not in DROPOUT_LAYERS]
        if not layers or unknown or len(set(layers)) != len(layers):
            raise ConfigError(f"uncertainty.dropout_layers: must be distinct names of {', '.join(DROPOUT_LAYERS)}, "
                              f"got {list(layers)!r}")
        if "rpn" in layers and self.fusion != "cluster":
            raise ConfigError("uncertainty.dropout_layers: 'rpn' varies the proposals from pass to pass, "
                              "so the passes share no proposal to fuse by; set uncertainty.fusion = 'cluster'")
        for name in ("masks", "fusion"):
            choices = ("frame", "proposal") if name == "masks" else ("proposal", "cluster")
            if getattr(self, name) not in choices:
                raise ConfigError(f"uncertainty.{name}: must be one of {choices}, got {getattr(self, name)!r}")

    def n_passes(self, mc_samples: int) -> int:
        """MC passes: ``passes``, or ``scoring.mc_samples`` when 0."""
        return self.passes or mc_samples

    def rate(self, model_dropout: float) -> float:
        """The test-time dropout rate: ``dropout``, or the model's when 0."""
        return self.dropout or model_dropout

    @property
    def head_layers(self) -> tuple[bool, bool, bool]:
        """Whether each of the head's three dropouts (fc1, fc2, fc3) is sampled."""
        return tuple(name in self.dropout_layers for name in HEAD_LAYERS)  # type: ignore[return-value]

    @property
    def samples_rpn(self) -> bool:
        return "rpn" in self.dropout_layers

    @property
    def n_members(self) -> int:
        """Detectors a round trains: ``members`` for ``deep_ensemble``, else 1."""
        return self.members if self.estimator == "deep_ensemble" else 1


def model_config(model: ModelConfig, uncertainty: UncertaintyConfig) -> ModelConfig:
    """The detector config an estimator trains: ``uncertainty.heads`` heads for
    ``multihead``, else ``model`` unchanged."""
    if uncertainty.estimator == "multihead":
        return replace(model, heads=uncertainty.heads)
    return model
