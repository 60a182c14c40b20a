"""Defaults shared by more than one stage. Stage-specific defaults live in each stage's config
dataclass (``LabelConfig``, ``ScoreConfig``, ...), next to the code that uses them."""

from __future__ import annotations

# Action-chunk length H: the scorer scores chunks of H actions, the policy predicts chunks of H.
CHUNK_HORIZON = 16

# lambda1, the weight of L_suc|fail in the paper's loss (eq. 9): carf_train's default, and the weight
# `carf export` gives progressive frames.
LAMBDA1 = 0.05
