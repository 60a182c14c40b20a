"""carf_data: ingest, tables, labels, synthetic failures, scorer, importance, segments, audit, viewer."""

from carf_data.core.errors import CarfError
from carf_data.core.store import Dataset

__version__ = "0.1.0"
__all__ = ["CarfError", "Dataset", "__version__"]
