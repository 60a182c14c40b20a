"""Test-wide settings."""

import os

from hypothesis import settings

# CI runs the property tests on a fixed sequence of examples, so that a submission's result does not
# depend on the draw; locally hypothesis keeps exploring new examples on every run.
settings.register_profile("ci", derandomize=True, deadline=None)
settings.register_profile("dev", deadline=None)
settings.load_profile("ci" if os.environ.get("CI") else "dev")
