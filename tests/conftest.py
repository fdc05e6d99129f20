from pathlib import Path

import pytest

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


@pytest.fixture(scope="session")
def shared_data() -> Path:
    """The real test sequences beside the repository; skips the test when absent."""
    if not SHARED_DATA.is_dir():
        pytest.skip(f"real test data not found at {SHARED_DATA}")
    return SHARED_DATA


def pytest_configure(config):
    # Test problems are small: one intra-op thread avoids thread-pool stalls on a shared
    # 2-core machine (benchmarks in scripts/ use every core).
    import torch

    torch.set_num_threads(1)
