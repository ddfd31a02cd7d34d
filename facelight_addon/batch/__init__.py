"""`batch`: many captures through the pipeline on Dask distributed (docs/batch.md)."""

from .manifest import load_manifest
from .run import BatchResult, run_batch

__all__ = ["BatchResult", "load_manifest", "run_batch"]
