"""Fixture: routers started for a test and stopped (SIGTERM, must exit 0) after it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.fabric.router_harness import launch_router, router_factory


@pytest.fixture
def start_router(tmp_path: Path) -> Iterator:
    """Factory: start_router(agents=2, *flags, creds_dir=None, run='t1'); stops every router it started."""
    yield from router_factory(tmp_path, launch_router)
