"""Shared fixtures. Multi-process tests are marked ``slow``: ``pytest -m 'not slow'`` skips them."""

from __future__ import annotations

import os

# Keep robot-constant caches of test runs apart from the user's.
os.environ.setdefault("TELEOP_CACHE_DIR", os.path.join(os.path.dirname(__file__), "..", ".cache",
                                                        "test-constants"))
