"""The pairs of a run computed in this process, as `sanex run` computes them."""

from __future__ import annotations

import hashlib

import pyarrow as pa

from engine.config import ExperimentConfig
from engine.runner import JobSpec, run_job


def run_pairs(variant: str, **overrides) -> pa.Table:
    config = ExperimentConfig(**overrides)
    return pa.concat_tables([r.pairs for r in run_job(JobSpec("r", variant, config))])


def pairs_hash(table: pa.Table) -> str:
    h = hashlib.sha256()
    for name in table.column_names:
        h.update(name.encode())
        h.update(repr(table.column(name).to_pylist()).encode())
    return h.hexdigest()


def reference_pairs(variant: str, config: dict, seed: int) -> pa.Table:
    """The same run as a served one, uninterrupted, in this process, without the run id."""
    return run_pairs(variant, **{**config, "seed": seed}).drop_columns(["run_id"])
