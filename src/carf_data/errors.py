"""The one exception type for mistakes a user can cause (bad file, missing topic, NaN, wrong shape).

The CLI prints ``CarfError`` as one line and exits non-zero; anything else is a bug and keeps its
traceback. Messages name the file, the episode and what to do.
"""

from __future__ import annotations


class CarfError(Exception):
    """A user-facing error: one line that names what is wrong, where, and the fix."""

    def __init__(self, message: str, *, path: str | None = None, episode: str | None = None, hint: str | None = None):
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
