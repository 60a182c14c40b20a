"""The ingest stage: recordings -> the ``episodes``, ``steps`` and ``frames/<camera>`` tables.

``stage`` (``carf ingest``: units, workers, incremental re-runs, the manifest's sources), ``mapping`` (the
TOML that names each column's topic / key), ``draft`` (``carf inspect --draft-mapping``), ``labels_source``
(where an episode's success label comes from) and ``sources/`` (one reader per recording format).

Reads: recording files. Writes: ``episodes``, ``steps``, ``frames/<camera>``, the manifest's sources.
May import: ``core``, ``executor``.
"""
