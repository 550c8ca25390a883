"""The estimator designs ``docs/results/uncertainty/estimators.csv`` measured, by name.

``scripts/uncertainty_estimators.py`` writes one row per (estimator, setting, score); a
setting names one ``[uncertainty]`` design (:class:`UncertaintyConfig`), so that a study
can tell which row describes its own scoring (:mod:`alwork.study.gate`).
"""

from __future__ import annotations

import re
from dataclasses import replace

from alwork.uncertainty.estimators import UncertaintyConfig

__all__ = ["MC_DESIGNS", "CLUSTER_DESIGNS", "table_design", "effective_design"]

MC_DESIGNS: dict[str, UncertaintyConfig] = {
    "paper (p model 0.5, fc1-fc3, 20 passes, frame masks)": UncertaintyConfig(),
    "p 0.1": UncertaintyConfig(dropout=0.1),
    "p 0.3": UncertaintyConfig(dropout=0.3),
    "10 passes": UncertaintyConfig(passes=10),
    "40 passes": UncertaintyConfig(passes=40),
    "masks per proposal": UncertaintyConfig(masks="proposal"),
    "fc1 only": UncertaintyConfig(dropout_layers=("fc1",)),
}
CLUSTER_DESIGNS: dict[str, UncertaintyConfig] = {
    "cluster fusion, fc1-fc3": UncertaintyConfig(fusion="cluster"),
    "cluster fusion, fc1-fc3 + rpn": UncertaintyConfig(fusion="cluster", dropout_layers=("fc1", "fc2", "fc3", "rpn")),
    # The RPN trained without dropout: a gentler test-time rate for it and the head.
    "cluster fusion, fc1-fc3 + rpn, p 0.1": UncertaintyConfig(
        fusion="cluster", dropout=0.1, dropout_layers=("fc1", "fc2", "fc3", "rpn")),
}
# Rows whose score does not depend on the design: one deterministic pass, the count.
ANY_DESIGN = {("deterministic", "one pass"), ("baseline", "count of fused detections")}
# The miss mass is read off the paper design's MC passes.
MISS_AWARE = ("miss_aware", "fused boxes 0.05 <= p < 0.5")
_MULTIHEAD = re.compile(r"^K = (?P<k>[0-9]+), proposal fusion$")


def table_design(estimator: str, setting: str) -> UncertaintyConfig | None | bool:
    """The design of a row of the estimator table: a :class:`UncertaintyConfig`, ``True``
    for a row any design gives (the deterministic pass, the count), ``None`` for one no
    round can give (the deep ensemble, which rounds do not train)."""
    if (estimator, setting) in ANY_DESIGN:
        return True
    if (estimator, setting) == MISS_AWARE:
        return MC_DESIGNS["paper (p model 0.5, fc1-fc3, 20 passes, frame masks)"]
    if estimator == "mc_dropout":
        return MC_DESIGNS.get(setting) or CLUSTER_DESIGNS.get(setting)
    m = _MULTIHEAD.match(setting)
    if estimator == "multihead" and m:
        return UncertaintyConfig(estimator="multihead", heads=int(m["k"]))
    return None


def effective_design(design: UncertaintyConfig, mc_samples: int) -> UncertaintyConfig:
    """``design`` with the fields its estimator does not read set to their defaults and
    the passes resolved against ``scoring.mc_samples``: two designs that score alike
    compare equal."""
    d = UncertaintyConfig()
    return replace(
        design,
        passes=design.n_passes(mc_samples) if design.estimator == "mc_dropout" else 0,
        heads=design.heads if design.estimator == "multihead" else d.heads,
        members=design.members if design.estimator == "deep_ensemble" else d.members,
        cluster_iou=design.cluster_iou if design.fusion == "cluster" else d.cluster_iou,
    )
