import os

import pytest


@pytest.fixture(scope="session", autouse=True)
def taichi_cpu():
    """Every test runs on the CPU backend, initialised once for the whole session."""
    from ferro_art.engine import backend

    return backend.init(os.environ.get("FERRO_ART_TEST_ARCH", "cpu"))
