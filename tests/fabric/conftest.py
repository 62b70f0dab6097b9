"""Fixtures: the access-control tests run against both routers a run can have.

``start_router`` is parametrized: a separate `swarm router` subprocess (two hops), and the world's own
router session (one hop), built from the same grants, credentials and access control. ``start_router_process``
is the subprocess alone, for what only a process has (its exit status, its error on a busy port).
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from tests.fabric.router_harness import launch_router, open_world_router, router_factory

ROUTERS = {"swarm-router": launch_router, "world-router": open_world_router}


@pytest.fixture(params=sorted(ROUTERS))
def start_router(request, tmp_path: Path) -> Iterator:
    """Factory: start_router(agents=2, *flags, creds_dir=None, run='t1'), of either kind; stops them after."""
    yield from router_factory(tmp_path, ROUTERS[request.param])


@pytest.fixture
def start_router_process(tmp_path: Path) -> Iterator:
    """Factory as ``start_router``, for `swarm router` subprocesses only."""
    yield from router_factory(tmp_path, launch_router)
