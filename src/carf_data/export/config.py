"""`carf export --format lerobot`'s settings, in a module of their own so that reading the defaults (the CLI's
help) imports neither polars nor pyarrow."""

from __future__ import annotations

from dataclasses import dataclass

from carf_data.core import schema as S
from carf_data.core.defaults import LAMBDA1

DEFAULT_KEEP = (S.SUCCESS_CLASS, S.PROGRESSIVE)  # the classes exported by default (selection)
DATA_FILE_SIZE_MB = 100  # LeRobot's DEFAULT_DATA_FILE_SIZE_IN_MB: a new data file once one reaches this size


def paper_lambda1() -> float:
    """lambda1, the weight of L_suc|fail in the paper's loss; defined once (``core.defaults``)."""
    return LAMBDA1


@dataclass(frozen=True)
class ExportConfig:
    """Everything `carf export --format lerobot` runs with; the CLI reads its defaults from here."""

    keep: tuple[str, ...] = DEFAULT_KEEP
    progressive_weight: float | None = None  # lambda_progressive of the weights; None: the paper's lambda1
    min_length: int = 1  # runs shorter than this many steps are left out
    cameras: tuple[str, ...] | None = None  # None: every camera of the dataset; () none
    fps: int | None = None  # None: the rounded median fps of the exported episodes
    task: str | None = None  # the task of episodes that have none
    robot_type: str | None = None
    overwrite: bool = False  # replace DIR if it holds an earlier carf export (only the files it lists)
    data_file_size_mb: int = DATA_FILE_SIZE_MB

    def class_weights(self) -> dict[str, float]:
        w = paper_lambda1() if self.progressive_weight is None else self.progressive_weight
        return {S.SUCCESS_CLASS: 1.0, S.PROGRESSIVE: float(w), S.FAILURE_CRITICAL: 0.0, S.INDETERMINATE: 0.0}
