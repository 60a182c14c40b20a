"""`carf experiment`: the paper's comparison (Table II, Table III) as a fair, resumable experiment.

- ``config``: the experiment file (TOML) and its validation;
- ``plan``: the cells, datasets and runs an experiment consists of, and where each lives;
- ``prepare``: one dataset per (task, setting): record, ingest, label, score, shared normalisation;
- ``runner``: train + evaluate every (task, setting, method, seed), resumable, in parallel (local worker
  processes or Ray tasks; the driver alone writes the records);
- ``provenance``: what each record was made from, and whether it is still current or stale;
- ``stats``: Wilson intervals, the scene-clustered paired bootstrap, per-seed differences, McNemar's exact test;
- ``report``: the tables (Markdown) and the figure (PNG).
"""
