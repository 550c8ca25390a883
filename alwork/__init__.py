"""alwork: an active-learning workbench for LiDAR 3D vehicle detection.

Conventions (frames, boxes, corners, BEV layout, the paper's equations and the
functions implementing them, the project's own choices) are written in
``docs/conventions.md``.
"""

__version__ = "0.1.0"
