"""ReviewConfig: the review page's defaults (``carf review --help`` prints them)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ReviewConfig:
    host: str = "127.0.0.1"  # never anything else: the page writes to the dataset
    port: int = 9878  # 0: any free port
    near_share: float = 0.25  # a chunk is near a threshold when |g - tau| < near_share * (tau1 - tau2)
    frame_cache_episodes: int = 8  # episodes whose encoded frames the server holds in memory at once


DEFAULTS = ReviewConfig()
