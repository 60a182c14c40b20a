"""`carf experiment`: the paper's comparison (Table II, Table III) as a fair, resumable experiment.

- ``config``: the experiment file (TOML) and its validation;
- ``plan``: the cells, datasets and runs an experiment consists of, and where each lives;
- ``prepare``: one dataset per (task, setting): record, ingest, label, score, shared normalisation;
- ``runner``: train + evaluate every (task, setting, method, seed), resumable, in parallel;
- ``stats``: Wilson intervals, McNemar's exact test and the paired bootstrap;
- ``report``: the tables (Markdown) and the figure (PNG).
"""
