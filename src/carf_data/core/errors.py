"""The one exception type for mistakes a user can cause (bad file, missing topic, NaN, wrong shape).

The CLI prints ``CarfError`` as one line and exits non-zero; anything else is a bug and keeps its
traceback. Messages name the file, the episode and what to do.
"""

from __future__ import annotations


class CarfError(Exception):
    """A user-facing error: one line that names what is wrong, where, and the fix."""

    def __init__(self, message: str, *, path: str | None = None, episode: str | None = None, hint: str | None = None):
        self.message = message  # without the file, episode and hint (to compare the causes of many files)
        self.path = path
        self.episode = episode
        self.hint = hint
        parts = []
        if path:
            parts.append(str(path))
        if episode:
            parts.append(f"episode {episode}")
        prefix = ": ".join(parts)
        text = f"{prefix}: {message}" if prefix else message
        if hint:
            text = f"{text} ({hint})"
        super().__init__(text)


class MappingMismatch(CarfError):
    """The mapping names a topic, field or index a file does not have. When every file of a run fails with the
    same one, the mapping is wrong, not the files: ingest then reports it once, as a mapping error."""
