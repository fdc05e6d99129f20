"""scripts/bench_flow.py on real video: DIS against the true flow of hololens-000."""

import numpy as np
import pytest

from script_loader import load_script
from wildpose.frontend.classical import DISConfig


def test_auc_counts_ties_half_and_orders():
    bf = load_script("bench_flow")
    assert bf.auc(np.array([0.9, 0.8, 0.1, 0.2]), np.array([True, True, False, False])) == 1.0
    assert bf.auc(np.array([0.1, 0.2, 0.9, 0.8]), np.array([True, True, False, False])) == 0.0
    assert bf.auc(np.array([0.5, 0.5]), np.array([True, False])) == 0.5


def test_dis_improves_on_its_start_and_its_confidence_ranks_the_error(shared_data):
    if not (shared_data / "hololens-000").is_dir():
        pytest.skip("hololens-000 not in the shared data")
    res = load_script("bench_flow").run((130, 142), [1, 2], 0.7, DISConfig())
    sharp = res["sharp"]
    # The start is 0.7 cells RMS off the truth; DIS brings the median cell well within it
    # (0.8 -> 0.3 cells on this sequence), and its confidence prefers the right cells.
    assert sharp["operator"]["median_cells"] < 0.6 * sharp["start"]["median_cells"]
    assert sharp["confidence"]["auc"] > 0.75
    shares = [b["share_of_cells"] for b in sharp["confidence"]["bins"]]
    assert abs(sum(shares) - 1) < 1e-6


def test_dis_recovers_a_start_five_cells_off(shared_data):
    # A new keyframe's geometry can be this far off; DIS's coarse levels bring it back
    # (0.31 cells median on frames 120-200). A candidate flow that only refines a near-true
    # start (a locally normalised image did, BENCHMARKS.md) fails here.
    if not (shared_data / "hololens-000").is_dir():
        pytest.skip("hololens-000 not in the shared data")
    sharp = load_script("bench_flow").run((130, 142), [1, 2], 5.0, DISConfig())["sharp"]
    assert sharp["start"]["median_cells"] > 3.0
    assert sharp["operator"]["median_cells"] < 0.6
