"""Fixture: routers started for a test and stopped (SIGTERM, must exit 0) after it."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.fabric.router_harness import Router, launch_router


@pytest.fixture
def start_router(tmp_path: Path) -> Iterator:
    """Factory: start_router(agents=2, *flags, creds_dir=None, run='t1'); stops every router it started."""
    started: list[Router] = []

    def start(agents: int = 2, *extra: str, creds_dir: Path | None = None, run: str = "t1", port=None) -> Router:
        router = launch_router(run, creds_dir or tmp_path / "creds", agents, *extra, port=port)
        started.append(router)
        return router

    yield start
    statuses = [router.stop() for router in started]
    assert statuses == [0] * len(started), "a router did not exit 0 on SIGTERM"
