"""Acquisition: the label budget, the rules that choose frames, k-center."""
