"""TravelUAV navigation metrics on small hand-computed episodes."""

from __future__ import annotations

import pytest

from mission.metrics import EpisodeResult, aggregate, evaluate_episode, path_length

TARGET = (100.0, 0.0, 0.0)


def ep(
    trajectory,
    stopped=True,
    gt_len=120.0,
    gt_end=(100.0, 0.0, 0.0),
    landing=None,
    target=TARGET,
) -> EpisodeResult:
    return EpisodeResult(
        stopped=stopped,
        final_position=trajectory[-1],
        trajectory=trajectory,
        target_position=target,
        gt_path_length_m=gt_len,
        gt_end_position=gt_end,
        landing_error_m=landing,
    )


def test_path_length_polyline():
    assert path_length([(0, 0, 0), (3, 4, 0), (3, 4, 12)]) == pytest.approx(17.0)
    assert path_length([(1, 2, 3)]) == 0.0 and path_length([]) == 0.0


def test_success_and_spl():
    # Flown 0 -> 60 -> 90: 90 m, ends 10 m from target. L = 120 - 20 = 100 > 90, so SPL = 1.
    m = evaluate_episode(ep([(0, 0, 0), (60, 0, 0), (90, 0, 0)]))
    assert m.success and m.oracle_success and m.spl == pytest.approx(1.0)
    assert m.ne_m == pytest.approx(10.0) and m.path_length_m == pytest.approx(90.0) and not m.hard
    # Detour: 0 -> (0, 80) -> (90, 80) -> (90, 0): 80 + 90 + 80 = 250 m. SPL = 100 / 250.
    m = evaluate_episode(ep([(0, 0, 0), (0, 80, 0), (90, 80, 0), (90, 0, 0)]))
    assert m.success and m.spl == pytest.approx(0.4)


def test_success_needs_stop_and_3d_distance():
    no_stop = evaluate_episode(ep([(0, 0, 0), (95, 0, 0)], stopped=False))
    assert not no_stop.success and no_stop.oracle_success and no_stop.spl == 0.0
    # 15 m north-ish and 15 m up: horizontally inside 20 m, but 3-D distance 21.2 m.
    above = evaluate_episode(ep([(0, 0, 0), (85, 0, -15)]))
    assert not above.success and not above.oracle_success
    assert evaluate_episode(ep([(0, 0, 0), (85, 0, -15)]), success_radius_m=25).success


def test_oracle_success_when_passing_by():
    m = evaluate_episode(ep([(0, 0, 0), (110, 0, 0), (200, 0, 0)], gt_end=(105.0, 0.0, 0.0)))
    assert not m.success and m.oracle_success and m.spl == 0.0
    assert m.ne_m == pytest.approx(95.0)  # to the END of the GT path, not the target


def test_final_position_is_counted_even_if_missing_from_trajectory():
    r = EpisodeResult(True, (90.0, 0.0, 0.0), [(0.0, 0.0, 0.0), (50.0, 0.0, 0.0)], TARGET, 120.0, TARGET)
    m = evaluate_episode(r)
    assert m.path_length_m == pytest.approx(90.0) and m.success


def test_spl_is_zero_when_gt_shorter_than_radius():
    m = evaluate_episode(ep([(95, 0, 0), (100, 0, 0)], gt_len=15.0))
    assert m.success and m.spl == 0.0


def test_aggregate_full_easy_hard():
    results = [
        # easy success: flown 100, L = 100 -> SPL 1, NE 0, landing error 2
        ep([(0, 0, 0), (100, 0, 0)], gt_len=120.0, landing=2.0),
        # easy failure (no stop), oracle success: ends 10 m from gt end, NE 10
        ep([(0, 0, 0), (90, 0, 0)], stopped=False, gt_len=250.0),
        # hard success: flown 400, L = 300 - 20 = 280 -> SPL 0.7, NE 5, landing error 4
        ep(
            [(0, 0, 0), (0, 400, 0)],
            gt_len=300.0,
            target=(0.0, 400.0, 0.0),
            gt_end=(0.0, 405.0, 0.0),
            landing=4.0,
        ),
        # hard failure: never near, NE 100
        ep([(0, 0, 0), (0, 0, 0)], gt_len=251.0, gt_end=(100.0, 0.0, 0.0)),
    ]
    rows = aggregate(results)
    full, easy, hard = rows["full"], rows["easy"], rows["hard"]
    assert full["n"] == 4 and easy["n"] == 2 and hard["n"] == 2
    assert full["sr"] == pytest.approx(50.0) and full["osr"] == pytest.approx(75.0)
    assert full["spl"] == pytest.approx(100 * (1.0 + 0.0 + 0.7 + 0.0) / 4)
    assert full["ne"] == pytest.approx((0 + 10 + 5 + 100) / 4)
    assert full["landing_error"] == pytest.approx(3.0)
    assert (
        easy["sr"] == pytest.approx(50.0)
        and easy["osr"] == pytest.approx(100.0)
        and easy["spl"] == pytest.approx(50.0)
    )
    assert (
        hard["sr"] == pytest.approx(50.0)
        and hard["osr"] == pytest.approx(50.0)
        and hard["spl"] == pytest.approx(35.0)
    )
    assert easy["landing_error"] == pytest.approx(2.0) and hard["ne"] == pytest.approx(52.5)


def test_aggregate_empty_rows():
    rows = aggregate([ep([(0, 0, 0), (100, 0, 0)], gt_len=100.0)])
    assert rows["hard"] == {"n": 0, "sr": None, "osr": None, "spl": None, "ne": None, "landing_error": None}
    assert rows["full"]["landing_error"] is None
    assert aggregate([])["full"]["n"] == 0


def test_wilson_interval_known_values_and_edges():
    from mission.metrics import wilson_interval

    lo, hi = wilson_interval(5, 10)
    assert lo == pytest.approx(0.2366, abs=1e-4) and hi == pytest.approx(0.7634, abs=1e-4)
    lo, hi = wilson_interval(0, 48)
    assert lo == pytest.approx(0.0, abs=1e-12) and 0.05 < hi < 0.1  # not the normal approximation's [0, 0]
    lo, hi = wilson_interval(48, 48)
    assert hi == pytest.approx(1.0) and 0.9 < lo < 0.95
    assert wilson_interval(125, 144)[0] < 125 / 144 < wilson_interval(125, 144)[1]
    with pytest.raises(ValueError):
        wilson_interval(3, 2)


def test_paired_comparison_counts_and_exact_sign_test():
    from mission.metrics import paired_comparison

    a = [True] * 10 + [False] * 6 + [True, False]
    b = [True] * 10 + [True] * 6 + [False, False]
    c = paired_comparison(a, b)
    assert (c.both, c.only_a, c.only_b, c.neither) == (10, 1, 6, 1)
    # 1 of 7 disagreements for A: 2 * (C(7,0) + C(7,1)) / 2^7 = 16 / 128.
    assert c.p_value == pytest.approx(0.125)
    assert paired_comparison(b, a).p_value == pytest.approx(0.125)  # symmetric
    assert paired_comparison([False] * 6, [True] * 6).p_value == pytest.approx(2 / 64)
    # Agreement everywhere, or disagreements split evenly: no evidence of a difference.
    assert paired_comparison(a, a).p_value == 1.0
    assert paired_comparison([True, False], [False, True]).p_value == 1.0
    with pytest.raises(ValueError):
        paired_comparison([True], [True, False])
