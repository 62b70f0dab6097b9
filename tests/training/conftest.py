"""Every training test runs with the settings a training process uses (see training.runtime)."""

from __future__ import annotations

import pytest

from training.runtime import configure_torch


@pytest.fixture(autouse=True, scope="session")
def _deterministic_torch():
    configure_torch(1)
