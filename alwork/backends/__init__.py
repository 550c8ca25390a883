"""Backends: what trains, scores and evaluates for a round (the detector, external commands), and the plug-in loader."""
