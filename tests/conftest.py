"""Shared pytest fixtures: where the third-party assets live, and the repo root."""

from __future__ import annotations

from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parent.parent
ASSETS = REPO_ROOT.parent / "shared" / "assets"


@pytest.fixture(scope="session")
def repo_root() -> Path:
    return REPO_ROOT


@pytest.fixture(scope="session")
def assets_dir() -> Path:
    """`../shared/assets` beside the checkout; tests that need it skip when it is absent."""
    if not ASSETS.is_dir():
        pytest.skip(f"third-party assets not found at {ASSETS} (see shared/assets/README.md)")
    return ASSETS


@pytest.fixture
def torch_one_thread():
    """Small models on a shared 2-core machine: one torch thread avoids OpenMP spin contention
    (which made these tests 10x slower under load). Use with
    ``pytestmark = pytest.mark.usefixtures("torch_one_thread")``."""
    import torch

    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)
