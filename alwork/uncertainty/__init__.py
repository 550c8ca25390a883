"""Uncertainty: the pure scores, MC sampling and the frame scores a round stores."""
