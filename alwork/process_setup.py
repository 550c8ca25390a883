"""Process-wide torch settings, made once where a process starts computing.

Library code never sets process globals; the process edges call :func:`set_up_process`:
the CLI (:func:`alwork.cli.main`, for the commands that compute), a study's worker
process or Ray task (:mod:`alwork.study.executor`), a scoring shard's Ray task
(:mod:`alwork.pool.shards`), and the scripts. A notebook or program that uses the library
directly calls it itself to compute exactly as the CLI does.
"""

from __future__ import annotations


def set_up_process(threads: int | None = None) -> None:
    """Flush denormal floats to zero, and compute on ``threads`` torch threads (None: keep
    torch's count).

    x86 CPUs compute with denormal floats (|x| < 1.2e-38) some 25x slower, and weight
    decay leaves weights there: after Table I's training, 262 of rpn.deltas' 4608 weights,
    which made its 1x1 convolution 7.5 ms a frame instead of 0.3 ms. Flushing them to zero
    changes no value above 1e-38. The setting is per thread, so it is made on the thread
    that computes (the process's main thread). The thread count changes how float sums are
    split, so runs meant to agree bit for bit use the same count.
    """
    import torch  # here, not at import: the CLI's torch-free commands never load it

    torch.set_flush_denormal(True)
    if threads is not None:
        torch.set_num_threads(max(1, int(threads)))
