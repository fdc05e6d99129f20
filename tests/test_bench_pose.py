"""scripts/bench_pose.py's draws: draw 0 is the calibration itself, later draws move only
the focal lengths, in their sixth significant digit."""

from script_loader import load_script


def test_draw_zero_is_the_calibration_and_draws_move_only_the_focal_lengths():
    bp = load_script("bench_pose")
    k = [495.56775700934576, 495.4819626168224, 269.50289719626164, 169.19411214953271]
    assert [float(v) for v in bp.jittered(k, 0)] == k
    for draw in (1, 3):
        fx, fy, cx, cy = (float(v) for v in bp.jittered(k, draw))
        assert abs(fx / k[0] - 1 - draw * bp.DRAW_JITTER) < 1e-12
        assert abs(fy / k[1] - 1 - draw * bp.DRAW_JITTER) < 1e-12
        assert (cx, cy) == (k[2], k[3])
