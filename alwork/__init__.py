"""alwork: an active-learning workbench for LiDAR 3D vehicle detection.

Conventions (frames, boxes, corners, BEV layout) follow ``shared/DESIGN.md``; the
project's own choices where that file is silent are written in ``README.md``.
"""

__version__ = "0.1.0"
