"""Defaults shared by more than one stage. Stage-specific defaults live in each stage's config
dataclass (``LabelConfig``, ``ScoreConfig``, ...), next to the code that uses them."""

from __future__ import annotations

# Action-chunk length H: the scorer scores chunks of H actions, the policy predicts chunks of H.
CHUNK_HORIZON = 16
