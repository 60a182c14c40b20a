"""The ingest stage: recordings -> the ``episodes``, ``steps`` and ``frames/<camera>`` tables.

``stage`` (``carf ingest``: units, workers, incremental re-runs, the manifest's sources), ``mapping`` (the
TOML that names each column's topic / key), ``draft`` (``carf inspect --draft-mapping``), ``labels_source``
(where an episode's success label comes from), ``remote`` (recordings on object storage: listed by the driver,
fetched by each worker) and ``sources/`` (one reader per recording format).

Reads: recording files (local, or objects behind fsspec URLs). Writes: ``episodes``, ``steps``,
``frames/<camera>``, the manifest's sources.
May import: ``core``, ``executor``.
"""
