"""alwork-centrenet: a detector alwork does not ship, plugged in by entry point.

- :mod:`alwork_centrenet.bev`: its own bird's-eye-view encoding and heatmap targets;
- :mod:`alwork_centrenet.model`: a single-stage centre-heatmap network with dropout and
  several heads;
- :mod:`alwork_centrenet.backend`: the alwork backend (train, MC-dropout score, evaluate);
- :mod:`alwork_centrenet.rules`: an acquisition rule (MI per box to label).
"""
