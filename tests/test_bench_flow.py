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


def test_flow_bias_is_the_relative_error_along_the_true_flow():
    bf = load_script("bench_flow")
    rng = np.random.default_rng(0)
    grid = rng.uniform(0, 60, (500, 2))
    truth = grid + rng.normal(0, 5, (500, 2))
    flow = truth - grid
    across = np.stack([-flow[:, 1], flow[:, 0]], 1)  # perpendicular: no bias along the flow
    ones = np.ones(500)
    assert abs(bf.flow_bias(grid + 0.98 * flow, truth, grid, ones) + 0.02) < 1e-9
    assert abs(bf.flow_bias(truth + 0.3 * across, truth, grid, ones)) < 1e-9
    # Weights pick the cells: only the second half is 5 % long.
    target = truth.copy()
    target[250:] = grid[250:] + 1.05 * flow[250:]
    w = np.r_[np.zeros(250), np.ones(250)]
    assert abs(bf.flow_bias(target, truth, grid, w) - 0.05) < 1e-9


def test_the_ground_truth_flow_is_about_one_percent_long(shared_data):
    # Scaled to 0.99 of K.txt's focal lengths, the truth sits closer to DIS's flow, and its
    # confidence-weighted bias shrinks by about that 1 % (the scaled
    # truth also explains the images better).
    if not (shared_data / "hololens-000").is_dir():
        pytest.skip("hololens-000 not in the shared data")
    bf = load_script("bench_flow")
    calib = bf.run((130, 142), [1, 2], 0.7, DISConfig())["sharp"]
    scaled = bf.run((130, 142), [1, 2], 0.7, DISConfig(), truth_focal_scale=0.99)["sharp"]
    bias, bias99 = calib["confidence"]["flow_bias_weighted"], scaled["confidence"]["flow_bias_weighted"]
    assert bias < -0.005
    assert 0.005 < bias99 - bias < 0.015
    assert scaled["operator"]["median_cells"] < calib["operator"]["median_cells"]


def test_full_resolution_flow_is_closer_to_the_truth_near_convergence(shared_data):
    # Started from the truth, as a converged BA offers it, DIS at the working resolution
    # refines the fast turn's pairs better than at half (frames 180-200: 0.18 -> 0.16 cells
    # median on sharp pairs, 0.36 -> 0.33 on blurred ones); the tracker then does better on
    # every bench (docs/decisions.md, `--flow-resolution`).
    if not (shared_data / "hololens-000").is_dir():
        pytest.skip("hololens-000 not in the shared data")
    bf = load_script("bench_flow")
    half = bf.run((180, 200), [1, 2], 0.0, DISConfig())
    full = bf.run((180, 200), [1, 2], 0.0, DISConfig().at_downsample(1))
    for kind in ("sharp", "blurred"):
        assert full[kind]["operator"]["median_cells"] < 0.95 * half[kind]["operator"]["median_cells"]
