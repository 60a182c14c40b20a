"""The score stage: train (or reuse) the progress scorer, score every chunk of every failed episode,
classify the chunks and write the curated set; ``stage`` is ``carf score``.

``config`` and ``scorer`` (the 3-layer MLP, paper III-B), ``chunks`` (which steps a chunk holds, g),
``bank`` (the scorer's step arrays, streamed from Parquet into mapped files, frames included),
``parts`` (inference a group of episodes at a time, locally or on Ray), ``segments``
(eq. 8: classes and maximal runs), ``curated`` (the training set, with a person's corrections),
``thresholds`` (tau1 / tau2 and their 1/K scaling), ``detection`` and ``failure_position`` (held-out
and recorded-failure metrics), ``blind_spot`` (the estimated blind spot: each synthetic kind held out in
turn, no recorded failure needed), ``checks`` (results that are probably wrong, said out loud).

Reads: ``episodes``, ``steps``, ``labels``, ``synthetic``, ``frames/<camera>``, ``annotations``.
Writes: ``scorer/``, ``scores``, ``segments``, ``curated``.
May import: ``core``, ``executor``, ``label``, ``annotate``.
"""
