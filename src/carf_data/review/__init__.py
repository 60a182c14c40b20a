"""The review page (``carf review DS``): a person walks through the failed episodes, the most uncertain
first, and corrects or accepts the scorer's classes without typing a step number.

A page of carf's own (HTML, a canvas timeline, plain JavaScript: ``assets/``, shipped as package data,
no CDN, so it works offline) served on 127.0.0.1 by a small threaded HTTP server of the standard
library. Every mark goes through ``carf_data.annotate``: annotations (the same rules as `carf
annotate`) and the ``reviews`` table (episodes accepted as they are). See ``docs/annotations.md``.

One idea per file, imports running one way::

    config    ReviewConfig, the defaults
    data      Scored (the failed episodes' chunks, read once), one episode as JSON, its frames
    queue     the review order: open first, then by chunks near tau1/tau2 or against the failure step
    summary   the running kappa between person and scorer (audit's measure)
    server    the HTTP server and its JSON API                 (config, data, queue, summary)
    assets/   index.html, review.js, review.css

Reads: ``episodes``, ``steps``, ``subtasks``, ``frames/<camera>``, ``scores``, ``annotations``, ``reviews``.
Writes: ``annotations``, ``reviews`` (through ``annotate``).
May import: ``core``, ``annotate``, ``score``, ``audit``, ``view``.
"""
