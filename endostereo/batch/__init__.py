"""Batch reconstruction over a Ray cluster: one Ray task per case, ``OUT/<case name>/`` each,
``OUT/batch.json`` for the whole batch (see docs/batch.md).

Modules: ``cases`` (CASE arguments -> cases and their output folders), ``cluster`` (start or
join Ray, resources per case), ``worker`` (the task and the progress monitor, run inside the
cluster), ``live`` (the live summary), ``runner`` (the driver loop, retries, batch.json).

Use from Python::

    from endostereo.batch import BatchOptions, run_batch
    summary = run_batch(["archive/*"], "results/", {"matcher": "sgbm"}, BatchOptions(address="auto"))
    print(summary.totals, [c.error for c in summary.failed])
"""
from endostereo.batch.cases import Case, collect_cases, is_batch_spec
from endostereo.batch.live import BatchProgress
from endostereo.batch.runner import BATCH_NAME, BatchOptions, BatchSummary, CaseOutcome, run_batch

__all__ = ["BATCH_NAME", "BatchOptions", "BatchProgress", "BatchSummary", "Case", "CaseOutcome", "collect_cases",
           "is_batch_spec", "run_batch"]
