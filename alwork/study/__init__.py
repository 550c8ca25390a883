"""Label-budget studies: many experiments of one config, and their report.

- ``run``: the study runner (every strategy x seed, plus a full-pool reference).
- ``report``: the tidy rounds table, the labels-saved table, the figures and the
  Markdown report, all read back from the pool database.
"""
