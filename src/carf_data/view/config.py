"""The viewer's defaults (the CLI reads them from here)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ViewConfig:
    """Defaults of the viewer (the CLI reads them from here)."""

    application_id: str = "carf"
    dataset_application_id: str = "carf_dataset"
    default_name: str = "segments"  # DS/views/<name>/ when tasks have different thresholds
    views_dir: str = "views"
    arrow_every: int = 6  # one motion arrow in 3D every this many steps
    arrow_lookahead: int = 4  # an arrow points from ee[t] to ee[t + lookahead]
    histogram_bins: int = 40
    web_port: int = 9090
    grpc_port: int = 9876
    serve_wait_s: float = 20.0  # how long to wait for the web viewer's port to open
    write_threads: int = 2  # episode files encoded and written beside the logging (rerun releases the GIL)


DEFAULTS = ViewConfig()
