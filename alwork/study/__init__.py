"""Label-budget studies: many experiments of one config, and their report.

- ``design``: the ``[study]`` section and the runs it plans (every strategy x seed,
  plus a full-pool reference), without torch.
- ``run``: the study runner.
- ``report``: the tidy rounds table, the labels-saved table, the figures and the
  Markdown report, all read back from the pool database.
"""
