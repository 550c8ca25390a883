"""The detector of Feng, Rosenbaum and Dietmayer (ITSC 2018, arXiv:1804.05132), Sec. III-IV.

``Detector(ModelConfig(), BevGrid())``: train mode returns a loss dict, eval mode a
``Detections`` per frame; ``Detector.features`` + ``Head.sample`` serve head-only
MC-dropout. See ``docs/model.md`` for the design choices.
"""

from alwork.model.architecture import ModelConfig, Variant
from alwork.model.detector import Detections, Detector, DetectorFeatures, check_grid
from alwork.model.head import Head

__all__ = ["Detections", "Detector", "DetectorFeatures", "Head", "ModelConfig", "Variant", "check_grid"]
