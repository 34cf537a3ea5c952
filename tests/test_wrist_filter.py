"""The wrist filter: jump and range gates, EMA, loss and re-acquisition."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from camteleop.config import TrackingConfig
from camteleop.errors import ConfigError, InvalidInputError
from camteleop.perception.wrist_filter import FilterReason, FilterResult, WristFilter

J = 0.25  # jump gate, m
R = 3.0  # marker range, m
N = 5  # lost after


def _run(filt: WristFilter, points: list[object]) -> list[FilterResult]:
    return [filt.update(p, t_s=0.033 * i) for i, p in enumerate(points)]  # type: ignore[arg-type]


def _p(x: float, y: float = 0.0, z: float = 0.5) -> np.ndarray:
    return np.array([x, y, z])


def test_first_point_starts_then_ema() -> None:
    f = WristFilter(ema_alpha=0.5)
    first = f.update(_p(0.1), 0.0)
    assert first.accepted and first.reason == FilterReason.REACQUIRED and not first.lost
    np.testing.assert_array_equal(first.p_filtered, _p(0.1))
    second = f.update(_p(0.2), 0.033)
    assert second.accepted and second.reason == FilterReason.ACCEPTED and second.reason == "accepted"
    np.testing.assert_allclose(second.p_filtered, 0.5 * _p(0.2) + 0.5 * _p(0.1))
    third = f.update(_p(0.3), 0.066)
    np.testing.assert_allclose(third.p_filtered, 0.5 * _p(0.3) + 0.5 * second.p_filtered)
    assert f.last_accepted_t_s == pytest.approx(0.066)
    assert third.p_filtered is not None and not third.p_filtered.flags.writeable


def test_jump_is_rejected_and_holds() -> None:
    f = WristFilter()
    held = _run(f, [_p(0.0), _p(0.05)])[-1].p_filtered
    res = f.update(_p(0.5), 0.1)  # 0.45 m from the last accepted point
    assert not res.accepted and res.reason == FilterReason.JUMP and not res.lost
    np.testing.assert_array_equal(res.p_filtered, held)
    back = f.update(_p(0.1), 0.13)  # the true track continues: accepted again
    assert back.accepted and back.reason == FilterReason.ACCEPTED


def test_gate_is_against_the_last_accepted_measurement() -> None:
    # Steady motion of 0.2 m per frame: the EMA lags by 0.2 m, so a gate on the estimate (0.4 m away) would
    # reject the hand; the gate on the last measurement (0.2 m) does not.
    f = WristFilter(ema_alpha=0.5)
    results = _run(f, [_p(0.2 * k - 1.0) for k in range(10)])
    assert all(r.accepted for r in results)


@pytest.mark.parametrize("bad", [_p(3.5), np.array([0.0, 0.0, -3.01]), _p(np.nan), _p(np.inf),
                                 np.array([1.0, -np.inf, 0.0])])
def test_out_of_range_and_non_finite_never_accepted(bad: np.ndarray) -> None:
    f = WristFilter()
    first = f.update(bad, 0.0)
    assert not first.accepted and first.lost and first.p_filtered is None
    expected = FilterReason.OUT_OF_RANGE if np.all(np.isfinite(bad)) else FilterReason.NAN
    assert first.reason == expected
    f.update(_p(0.0), 0.033)
    held = f.update(bad, 0.066)
    assert not held.accepted and held.reason == expected and not held.lost
    np.testing.assert_array_equal(held.p_filtered, _p(0.0))


def test_missing_before_any_track() -> None:
    res = WristFilter().update(None, 0.0)
    assert not res.accepted and res.lost and res.reason == FilterReason.MISSING
    assert res.p_filtered is None


def test_loss_after_n_and_clean_reacquire() -> None:
    f = WristFilter(lost_after_frames=N)
    _run(f, [_p(0.0), _p(0.02)])
    rejects = _run(f, [None, _p(np.nan), _p(2.0), None, _p(9.0)])
    assert [r.lost for r in rejects] == [False] * (N - 1) + [True]
    assert all(r.p_filtered is not None for r in rejects[:-1]) and rejects[-1].p_filtered is None
    assert f.lost and f.last_accepted_t_s is None
    # Re-acquire far from the stale point: no jump gate, no blending.
    res = f.update(_p(-1.5, 0.4), 1.0)
    assert res.accepted and res.reason == FilterReason.REACQUIRED and not res.lost
    np.testing.assert_array_equal(res.p_filtered, _p(-1.5, 0.4))


def test_repeated_jumps_lose_then_reacquire_the_moved_hand() -> None:
    # The hand moved while it was hidden: the new position fails the gate until the track is lost.
    f = WristFilter(lost_after_frames=3)
    _run(f, [_p(0.0), _p(0.0)])
    results = _run(f, [_p(1.0)] * 4)
    assert [r.reason for r in results] == [FilterReason.JUMP] * 3 + [FilterReason.REACQUIRED]
    assert results[2].lost and results[3].accepted
    np.testing.assert_array_equal(results[3].p_filtered, _p(1.0))


def test_first_point_outlier_does_not_lock_out_the_true_track() -> None:
    f = WristFilter()
    outlier, track = _p(2.0, 1.0), [_p(0.1 + 0.01 * k) for k in range(6)]
    results = _run(f, [outlier, *track])
    assert results[0].accepted  # nothing to compare it with yet
    assert results[1].accepted and results[1].reason == FilterReason.REACQUIRED  # restart on the true track
    np.testing.assert_array_equal(results[1].p_filtered, track[0])
    for r in results[1:]:
        assert r.accepted and r.p_filtered is not None
        assert np.linalg.norm(r.p_filtered - outlier) > 1.5


def test_outlier_after_the_first_point_costs_one_frame() -> None:
    f = WristFilter()
    results = _run(f, [_p(0.1), _p(2.0, 1.0), _p(0.11), _p(0.12)])
    assert results[2].reason == FilterReason.REACQUIRED
    np.testing.assert_array_equal(results[2].p_filtered, _p(0.11))
    assert results[3].reason == FilterReason.ACCEPTED


def test_outlier_in_an_established_track_is_held() -> None:
    f = WristFilter()
    results = _run(f, [_p(0.1), _p(0.11), _p(2.0, 1.0), _p(0.12)])
    assert results[2].reason == FilterReason.JUMP and not results[2].accepted
    np.testing.assert_array_equal(results[2].p_filtered, results[1].p_filtered)
    assert results[3].reason == FilterReason.ACCEPTED


def test_reset() -> None:
    f = WristFilter()
    _run(f, [_p(0.0), _p(0.0)])
    f.reset()
    assert f.lost
    res = f.update(_p(1.0), 1.0)
    assert res.reason == FilterReason.REACQUIRED
    np.testing.assert_array_equal(res.p_filtered, _p(1.0))


def test_from_config_and_validation() -> None:
    f = WristFilter.from_config(TrackingConfig(jump_max_m=0.1, ema_alpha=0.3, lost_after_frames=2))
    assert (f.jump_max_m, f.ema_alpha, f.lost_after_frames, f.marker_range_max_m) == (0.1, 0.3, 2, 3.0)
    for kwargs in ({"jump_max_m": 0.0}, {"jump_max_m": math.nan}, {"marker_range_max_m": -1.0},
                   {"ema_alpha": 0.0}, {"ema_alpha": 1.5}, {"lost_after_frames": 0}, {"lost_after_frames": 2.5}):
        with pytest.raises(ConfigError):
            WristFilter(**kwargs)  # type: ignore[arg-type]
    f = WristFilter()
    with pytest.raises(InvalidInputError, match="3 numbers"):
        f.update(np.zeros(2), 0.0)
    with pytest.raises(InvalidInputError, match="3 numbers"):
        f.update("abc", 0.0)  # type: ignore[arg-type]
    with pytest.raises(InvalidInputError, match="t_s"):
        f.update(np.zeros(3), math.nan)


# --- properties over random streams -------------------------------------------------------------------------

_finite = st.floats(-4.0, 4.0, allow_nan=False)
_points = st.one_of(
    st.none(),
    st.tuples(_finite, _finite, _finite).map(np.array),  # anywhere, in or out of range
    st.tuples(st.floats(-0.3, 0.3), st.floats(-0.3, 0.3), st.floats(-0.3, 0.3)).map(np.array),  # small moves
    st.sampled_from([np.array([np.nan, 0.0, 0.0]), np.array([0.0, np.inf, 1.0])]),
)


def _walk(steps: list[object]) -> list[object]:
    """Turn small-move entries into a random walk near the origin so that many updates pass the gates."""
    out: list[object] = []
    pos = np.zeros(3)
    for s in steps:
        if isinstance(s, np.ndarray) and np.all(np.isfinite(s)) and np.all(np.abs(s) <= 0.3):
            pos = pos + s
            out.append(pos.copy())
        else:
            out.append(s)
    return out


@settings(max_examples=300, deadline=None)
@given(steps=st.lists(_points, min_size=1, max_size=60), alpha=st.floats(0.05, 1.0),
       jump=st.floats(0.05, 0.5), lost_after=st.integers(1, 6))
def test_filter_invariants(steps: list[object], alpha: float, jump: float, lost_after: int) -> None:
    f = WristFilter(jump_max_m=jump, marker_range_max_m=R, ema_alpha=alpha, lost_after_frames=lost_after)
    prev: np.ndarray | None = None
    rejected_in_row = 0
    for i, p in enumerate(_walk(steps)):
        res = f.update(p, 0.033 * i)  # type: ignore[arg-type]
        assert res.lost == (res.p_filtered is None) == f.lost
        if res.accepted:
            assert isinstance(p, np.ndarray) and np.all(np.isfinite(p)) and np.linalg.norm(p) <= R
            rejected_in_row = 0
        else:
            rejected_in_row += 1
            if p is None:
                assert res.reason == FilterReason.MISSING
            elif not np.all(np.isfinite(p)):
                assert res.reason == FilterReason.NAN
            elif np.linalg.norm(p) > R:
                assert res.reason == FilterReason.OUT_OF_RANGE
            else:
                assert res.reason == FilterReason.JUMP
        if res.reason == FilterReason.ACCEPTED:
            # The estimate never moves more than the jump gate per accepted step.
            assert prev is not None and res.p_filtered is not None
            assert np.linalg.norm(res.p_filtered - prev) <= jump * (1 + 1e-9) + 1e-12
        elif res.reason == FilterReason.REACQUIRED:
            np.testing.assert_array_equal(res.p_filtered, p)
        elif not res.lost:
            np.testing.assert_array_equal(res.p_filtered, prev)  # hold
        if rejected_in_row >= lost_after:
            assert res.lost
        if res.p_filtered is not None:
            assert np.linalg.norm(res.p_filtered) <= R * (1 + 1e-12)  # a blend of in-range points stays in range
        prev = res.p_filtered
