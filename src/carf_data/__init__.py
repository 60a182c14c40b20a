"""carf_data: ingest, tables, labels, synthetic failures, scorer, importance, segments, audit, viewer.

``Dataset`` and ``CarfError`` are imported on first use, so that importing a light module of the package (a
stage's config, ``carf --help``) does not pay for polars and pyarrow."""

__version__ = "0.1.0"
__all__ = ["CarfError", "Dataset", "__version__"]


def __getattr__(name: str):
    if name == "Dataset":
        from carf_data.core.store import Dataset

        return Dataset
    if name == "CarfError":
        from carf_data.core.errors import CarfError

        return CarfError
    raise AttributeError(f"module 'carf_data' has no attribute {name!r}")
