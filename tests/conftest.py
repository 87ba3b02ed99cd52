"""Shared test helpers: where the official fixtures live, and float64 on demand."""
from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


def fixtures_root() -> Path:
    """``$EMATCH_FIXTURES`` if set, else ``../shared/fixtures`` beside the repository."""
    env = os.environ.get("EMATCH_FIXTURES")
    return Path(env) if env else REPO.parent / "shared" / "fixtures"


def official_fixture(name: str) -> Path:
    """Path of ``official/<name>``; skips (or fails under ``CI=true``) when it is absent."""
    path = fixtures_root() / "official" / name
    if not path.exists():
        msg = f"official fixture {path} not found (set EMATCH_FIXTURES to the fixtures folder)"
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return path


@pytest.fixture(scope="session")
def parity_npz():
    import numpy as np

    return dict(np.load(official_fixture("parity.npz")))


@pytest.fixture(scope="session")
def official_weights_path() -> Path:
    return official_fixture("weights.pth")
