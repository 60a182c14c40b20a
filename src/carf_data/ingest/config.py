"""`carf ingest`'s run settings, in a module of their own so that reading the defaults (the CLI's help) imports
neither numpy nor pyarrow."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

from carf_data.executor import cluster


@dataclass(frozen=True)
class IngestConfig:
    """Knobs of the ingest run (the mapping says what to read; this says how)."""

    workers: int = 1  # processes reading units in parallel (this one and workers - 1 helpers; carf_data.executor.local)
    skip_bad: bool = False  # a bad unit is reported either way; with skip_bad the run still succeeds
    prune: bool = False  # drop episodes of sources not found under this run's SRC paths
    ray: str | None = None  # a Ray address ("local", "auto", ray://...): one Ray task per unit (carf_data.executor.cluster)
    ray_retries: int = cluster.RETRIES  # re-runs of a Ray task whose worker died, before the run fails (nothing published)
    # fsspec options for URL sources (s3://...): (key, value) pairs of --storage-option; carf_data.ingest.remote
    storage_options: tuple[tuple[str, Any], ...] = ()
