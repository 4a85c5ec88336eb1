import pytest

from mocapbench.adapters.treadmill.steady import SteadyStateDetector


def test_steady_only_after_the_hold_time_within_tolerance() -> None:
    detector = SteadyStateDetector(target_kmh=4.0, tolerance_kmh=0.1, hold_s=2.0)
    assert not detector.update(0.0, 3.5)
    assert not detector.update(1.0, 3.95)
    assert not detector.update(2.5, 4.05)
    assert detector.update(3.0, 4.02)
    assert detector.inside_since == 1.0


def test_one_reading_outside_tolerance_restarts_the_hold() -> None:
    detector = SteadyStateDetector(target_kmh=6.0, tolerance_kmh=0.1, hold_s=1.0)
    detector.update(0.0, 6.0)
    detector.update(0.9, 6.0)
    assert not detector.update(0.95, 5.8)  # a foot-strike dip beyond tolerance
    assert not detector.update(1.5, 6.0)
    assert detector.update(2.5, 6.0)


def test_retarget_requires_steadiness_again() -> None:
    detector = SteadyStateDetector(target_kmh=4.0, tolerance_kmh=0.1, hold_s=0.5)
    detector.update(0.0, 4.0)
    assert detector.update(1.0, 4.0)
    detector.retarget(6.0)
    assert not detector.steady
    assert not detector.update(1.1, 4.0)


def test_quantised_device_speed_is_steady_with_a_tolerance_above_quantisation() -> None:
    # 4 km/h on a 0.1-mph device runs at 4.023 km/h
    detector = SteadyStateDetector(target_kmh=4.0, tolerance_kmh=0.05, hold_s=0.0)
    assert detector.update(0.0, 4.023)


def test_time_going_backwards_is_an_error() -> None:
    detector = SteadyStateDetector(target_kmh=4.0)
    detector.update(1.0, 4.0)
    with pytest.raises(ValueError):
        detector.update(0.5, 4.0)
