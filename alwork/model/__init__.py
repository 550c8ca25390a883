"""The detector of Feng, Rosenbaum and Dietmayer (ITSC 2018, arXiv:1804.05132), Sec. III-IV.

``Detector(ModelConfig(), BevGrid())``: train mode returns a loss dict, eval mode a
``Detections`` per frame; ``Detector.features`` + ``Head.sample`` serve head-only
MC-dropout. See ``docs/model.md`` for the design choices.
"""

import torch

from alwork.model.architecture import ModelConfig, Variant
from alwork.model.detector import Detections, Detector, DetectorFeatures, check_grid
from alwork.model.head import Head

# x86 CPUs compute with denormal floats (|x| < 1.2e-38) some 25x slower, and weight decay
# leaves weights there: after Table I's training, 262 of rpn.deltas' 4608 weights, which
# made its 1x1 convolution 7.5 ms a frame instead of 0.3 ms. Flushing them to zero changes
# no value above 1e-38. (Per thread: the main thread of every process that builds a model.)
torch.set_flush_denormal(True)

__all__ = ["Detections", "Detector", "DetectorFeatures", "Head", "ModelConfig", "Variant", "check_grid"]
