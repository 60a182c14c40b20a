"""`carf audit`'s settings, in a module of their own so that reading the defaults (the CLI's help) imports
neither polars nor pyarrow."""

from __future__ import annotations

from dataclasses import dataclass

GRID = (0.05, 0.1, 0.15, 0.2, 0.25, 0.35, 0.5, 0.75)  # threshold magnitudes, in units of 1/K


@dataclass(frozen=True)
class AuditConfig:
    tau1_grid: tuple[float, ...] = GRID  # tau1 = x / K
    tau2_grid: tuple[float, ...] = GRID  # tau2 = -x / K
    false_alarm_budget: float = 0.05  # the most false alarms (and progressive false alarms) accepted
    bins: int = 60  # histogram bins
    target: str = "detection"  # what the recommended pair optimises: "detection" or "annotations" (kappa)
    min_annotated_chunks: int = 50  # fewer annotated chunks: the agreement is reported with a warning


TARGETS = ("detection", "annotations")
