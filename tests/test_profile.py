"""Tests of InsertionProfile, RotationSchedule and the geometry checks of simulate."""

from __future__ import annotations

import dataclasses
import math
import warnings

import numpy as np
import pytest

from needle_id.errors import NeedleIdError, PresetWarning, ProfileError
from needle_id.model import InsertionProfile, RotationSchedule, SimulationSettings, simulate
from needle_id.params import needle_preset, template_preset, tissue_preset


@pytest.fixture(scope="module")
def needle18g():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", PresetWarning)
        return needle_preset("brachytherapy-18G")


@pytest.fixture(scope="module")
def gel():
    return tissue_preset("gelatin")


@pytest.fixture()
def pw():
    """10 mm/s for 1 s, pause 0.5 s, 5 mm/s for 2 s: 0 -> 10 mm -> 10 mm -> 20 mm."""
    return InsertionProfile.piecewise([(1.0, 0.01), (0.5, 0.0), (2.0, 0.005)])


# ---------------------------------------------------------------------------
# InsertionProfile validation
# ---------------------------------------------------------------------------
@pytest.mark.parametrize("t,bad_index", [
    ([0.0, 2.0, 1.0], 2),   # decreasing
    ([0.0, 1.0, 1.0], 2),   # duplicated
    ([0.0, 0.0, 1.0], 1),   # duplicated at the start
    ([0.0, 1.0, 2.0, 1.5, 3.0], 3),
])
def test_profile_rejects_non_increasing_times(t, bad_index):
    x = np.linspace(0.0, 0.01, len(t))
    with pytest.raises(ProfileError) as exc:
        InsertionProfile.from_samples(t, x)
    msg = str(exc.value)
    assert "strictly increasing" in msg
    assert f"sample {bad_index}" in msg


@pytest.mark.parametrize("t,x,bad_index", [
    ([0.0, math.nan, 2.0], [0.0, 0.001, 0.002], 1),
    ([0.0, 1.0, 2.0], [0.0, 0.001, math.nan], 2),
    ([0.0, 1.0, math.inf], [0.0, 0.001, 0.002], 2),
    ([0.0, 1.0], [-math.inf, 0.001], 0),
])
def test_profile_rejects_non_finite_samples(t, x, bad_index):
    with pytest.raises(ProfileError, match=f"sample {bad_index} is not finite"):
        InsertionProfile.from_samples(t, x)


def test_profile_rejects_negative_positions():
    with pytest.raises(ProfileError) as exc:
        InsertionProfile.from_samples([0.0, 1.0, 2.0], [0.0, 0.005, -1e-6])
    msg = str(exc.value)
    assert "sample 2" in msg and ">= 0" in msg


@pytest.mark.parametrize("t,x", [([], []), ([0.0], [0.0])])
def test_profile_needs_two_samples(t, x):
    with pytest.raises(ProfileError, match="at least two samples"):
        InsertionProfile.from_samples(t, x)


@pytest.mark.parametrize("t,x", [
    ([0.0, 1.0, 2.0], [0.0, 0.001]),
    ([[0.0, 1.0]], [[0.0, 0.001]]),
])
def test_profile_rejects_mismatched_shapes(t, x):
    with pytest.raises(ProfileError, match="1-D"):
        InsertionProfile.from_samples(t, x)


def test_profile_errors_are_value_errors():
    with pytest.raises(ValueError):
        InsertionProfile.from_samples([0.0], [0.0])
    with pytest.raises(NeedleIdError):
        InsertionProfile.from_samples([0.0], [0.0])


def test_from_samples_shifts_time_to_zero_and_is_read_only():
    p = InsertionProfile.from_samples([2.0, 3.0, 4.0], [0.0, 0.001, 0.003], label="log")
    np.testing.assert_allclose(p.time_s, [0.0, 1.0, 2.0])
    assert p.label == "log"
    assert p.duration_s == 2.0 and p.max_depth_m == 0.003
    with pytest.raises(ValueError):
        p.time_s[0] = 5.0
    with pytest.raises(ValueError):
        p.position_m[1] = 5.0
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.label = "x"  # type: ignore[misc]


def test_from_samples_copies_its_input():
    t = np.array([0.0, 1.0])
    x = np.array([0.0, 0.01])
    p = InsertionProfile.from_samples(t, x)
    x[1] = 1.0
    assert p.max_depth_m == 0.01


@pytest.mark.parametrize("v", [0.0, -0.01, math.nan, math.inf])
def test_constant_velocity_rejects_bad_velocity(v):
    with pytest.raises(ProfileError, match="velocity"):
        InsertionProfile.constant_velocity(v, 0.02)


@pytest.mark.parametrize("d", [0.0, -0.01, math.nan, math.inf])
def test_constant_velocity_rejects_bad_depth(d):
    with pytest.raises(ProfileError, match="depth"):
        InsertionProfile.constant_velocity(0.01, d)


def test_constant_velocity_profile():
    p = InsertionProfile.constant_velocity(0.01, 0.03)
    assert p.duration_s == pytest.approx(3.0)
    assert p.max_depth_m == pytest.approx(0.03)
    assert p.max_speed_m_s == pytest.approx(0.01)
    assert p.label == "10 mm/s to 30 mm"
    assert p.breakpoints_s().size == 0
    assert p.position(1.5) == pytest.approx(0.015)
    np.testing.assert_allclose(p.velocity([0.0, 1.0, 3.0]), 0.01)
    assert p.time_at_depth(0.012) == pytest.approx(1.2)


# ---------------------------------------------------------------------------
# piecewise profiles
# ---------------------------------------------------------------------------
def test_piecewise_knots_and_pause(pw):
    np.testing.assert_allclose(pw.time_s, [0.0, 1.0, 1.5, 3.5])
    np.testing.assert_allclose(pw.position_m, [0.0, 0.01, 0.01, 0.02])
    np.testing.assert_allclose(pw.segment_velocity_m_s, [0.01, 0.0, 0.005])
    assert pw.duration_s == pytest.approx(3.5)
    assert pw.max_depth_m == pytest.approx(0.02)
    assert pw.max_speed_m_s == pytest.approx(0.01)


def test_piecewise_velocity(pw):
    t = [0.0, 0.5, 1.0, 1.2, 1.5, 1.50001, 2.0, 3.5]
    # at a knot: the velocity of the interval ending there (t=0: the first interval)
    expected = [0.01, 0.01, 0.01, 0.0, 0.0, 0.005, 0.005, 0.005]
    np.testing.assert_allclose(pw.velocity(t), expected)


def test_piecewise_position(pw):
    t = np.array([0.0, 0.25, 1.0, 1.25, 1.5, 2.5, 3.5])
    expected = [0.0, 0.0025, 0.01, 0.01, 0.01, 0.015, 0.02]
    np.testing.assert_allclose(pw.position(t), expected, atol=1e-15)
    # outside the profile the position is held
    assert pw.position(10.0) == pytest.approx(0.02)


def test_piecewise_breakpoints(pw):
    np.testing.assert_allclose(pw.breakpoints_s(), [1.0, 1.5])


def test_breakpoints_ignore_small_velocity_changes():
    p = InsertionProfile.piecewise([(1.0, 0.010), (1.0, 0.01005), (1.0, 0.005)])
    # 0.5 % change is below the default 1 % threshold; the halving is not
    np.testing.assert_allclose(p.breakpoints_s(), [2.0])
    np.testing.assert_allclose(p.breakpoints_s(rel_change=1e-3), [1.0, 2.0])


def test_piecewise_time_at_depth(pw):
    assert pw.time_at_depth(0.0) == 0.0
    assert pw.time_at_depth(0.005) == pytest.approx(0.5)
    assert pw.time_at_depth(0.01) == pytest.approx(1.0)      # first reached, before the pause
    assert pw.time_at_depth(0.015) == pytest.approx(2.5)     # 1.5 s + 5 mm / (5 mm/s)
    assert pw.time_at_depth(0.02) == pytest.approx(3.5)
    with pytest.raises(ProfileError, match="never reached"):
        pw.time_at_depth(0.021)


def test_time_at_depth_with_retraction_returns_first_crossing():
    p = InsertionProfile.from_samples([0.0, 1.0, 2.0, 3.0], [0.0, 0.01, 0.005, 0.015])
    assert p.time_at_depth(0.007) == pytest.approx(0.7)
    assert p.time_at_depth(0.012) == pytest.approx(2.0 + 0.007 / 0.01)
    assert p.max_speed_m_s == pytest.approx(0.01)
    assert p.segment_velocity_m_s[1] == pytest.approx(-0.005)


@pytest.mark.parametrize("dur", [0.0, -1.0, math.nan])
def test_piecewise_rejects_bad_durations(dur):
    with pytest.raises(ProfileError, match="duration"):
        InsertionProfile.piecewise([(1.0, 0.01), (dur, 0.01)])


def test_piecewise_rejects_retraction_above_surface():
    with pytest.raises(ProfileError, match="sample 2"):
        InsertionProfile.piecewise([(1.0, 0.01), (2.0, -0.01)])


def test_piecewise_rejects_non_finite_velocity():
    with pytest.raises(ProfileError, match="not finite"):
        InsertionProfile.piecewise([(1.0, math.inf)])


# ---------------------------------------------------------------------------
# RotationSchedule
# ---------------------------------------------------------------------------
def test_rotation_schedule_rejects_depths_and_times():
    with pytest.raises(ProfileError, match="not both"):
        RotationSchedule(depths_m=(0.01,), times_s=(1.0,))


@pytest.mark.parametrize("kw", [
    dict(depths_m=(0.02, 0.01)), dict(depths_m=(0.01, 0.01)),
    dict(times_s=(2.0, 1.0)), dict(times_s=(1.0, 1.0)),
])
def test_rotation_schedule_rejects_non_increasing(kw):
    with pytest.raises(ProfileError, match="strictly increasing"):
        RotationSchedule(**kw)


@pytest.mark.parametrize("kw", [dict(depths_m=(math.nan,)), dict(times_s=(1.0, math.inf))])
def test_rotation_schedule_rejects_non_finite(kw):
    with pytest.raises(ProfileError, match="finite"):
        RotationSchedule(**kw)


@pytest.mark.parametrize("sign", [0, 2, -2])
def test_rotation_schedule_rejects_bad_initial_sign(sign):
    with pytest.raises(ProfileError, match="initial_sign"):
        RotationSchedule(initial_sign=sign)


def test_rotation_schedule_constructors_and_reversed():
    r = RotationSchedule.at_depths_mm(10, 20, initial_sign=-1)
    assert r.depths_m == pytest.approx((0.01, 0.02))
    assert r.times_s == () and r.initial_sign == -1
    rr = r.reversed()
    assert rr.initial_sign == 1 and rr.depths_m == r.depths_m
    # lists are normalised to tuples of floats
    assert RotationSchedule(depths_m=[0.01]).depths_m == (0.01,)
    with pytest.raises(dataclasses.FrozenInstanceError):
        r.initial_sign = 1  # type: ignore[misc]


def test_event_times_from_depths(pw):
    cv = InsertionProfile.constant_velocity(0.01, 0.03)
    np.testing.assert_allclose(RotationSchedule.at_depths_mm(10, 20).event_times_s(cv), [1.0, 2.0])
    np.testing.assert_allclose(RotationSchedule.at_depths_mm(5, 15).event_times_s(pw), [0.5, 2.5])
    assert RotationSchedule().event_times_s(cv).size == 0


def test_event_times_from_times():
    cv = InsertionProfile.constant_velocity(0.01, 0.03)
    np.testing.assert_allclose(RotationSchedule(times_s=(0.5, 2.0)).event_times_s(cv), [0.5, 2.0])


@pytest.mark.parametrize("depth_mm", [50.0, 30.0, 0.0, -5.0])
def test_event_times_rejects_depths_outside_insertion(depth_mm):
    cv = InsertionProfile.constant_velocity(0.01, 0.03)
    with pytest.raises(ProfileError) as exc:
        RotationSchedule.at_depths_mm(depth_mm).event_times_s(cv)
    msg = str(exc.value)
    assert "outside the insertion" in msg and "(0, 30) mm" in msg


@pytest.mark.parametrize("t", [3.0, 5.0, 0.0, -1.0])
def test_event_times_rejects_times_outside_insertion(t):
    cv = InsertionProfile.constant_velocity(0.01, 0.03)
    with pytest.raises(ProfileError, match="outside the insertion"):
        RotationSchedule(times_s=(t,)).event_times_s(cv)


# ---------------------------------------------------------------------------
# geometry checks of simulate
# ---------------------------------------------------------------------------
def test_simulate_rejects_depth_beyond_needle_length(needle18g, gel):
    prof = InsertionProfile.constant_velocity(0.01, 0.25)
    with pytest.raises(ProfileError) as exc:
        simulate(needle18g, gel, prof)
    msg = str(exc.value)
    assert "needle length" in msg and "250 mm" in msg and "200 mm" in msg


def test_simulate_rejects_template_insertion_too_deep(needle18g, gel):
    # room = 200 - 5 - 20 = 175 mm: fine without the template, too deep with it
    prof = InsertionProfile.constant_velocity(0.01, 0.18)
    with pytest.raises(ProfileError) as exc:
        simulate(needle18g, gel, prof, template=template_preset())
    msg = str(exc.value)
    assert "template" in msg and "175 mm" in msg


def test_simulate_rejects_rotation_outside_insertion(needle18g, gel):
    prof = InsertionProfile.constant_velocity(0.01, 0.015)
    with pytest.raises(ProfileError, match="outside the insertion"):
        simulate(needle18g, gel, prof, rotations=RotationSchedule.at_depths_mm(20))


def test_simulate_rejects_profile_that_never_moves(needle18g, gel):
    prof = InsertionProfile.from_samples([0.0, 1.0], [0.0, 0.0])
    with pytest.raises(ProfileError, match="never moves"):
        simulate(needle18g, gel, prof)


def test_simulate_short_piecewise_insertion_with_template_and_rotation(needle18g, gel):
    prof = InsertionProfile.piecewise([(1.0, 0.01), (0.2, 0.0), (1.0, 0.005)])   # to 15 mm
    rot = RotationSchedule.at_depths_mm(12.5)
    res = simulate(needle18g, gel, prof, rotations=rot, template=template_preset(),
                   settings=SimulationSettings(n_modes=3))
    assert res.depth_m[-1] == pytest.approx(0.015)
    assert res.time_s[-1] == pytest.approx(2.2)
    assert np.all(np.diff(res.time_s) > 0)
    # rotation at 12.5 mm: 1.2 s + 2.5 mm / (5 mm/s)
    np.testing.assert_allclose(res.info["rotations"]["event_times_s"], [1.7])
    assert res.info["template"] is not None
    assert np.isfinite(res.final_tip_deflection_m)
    # the breakpoints and the rotation are grid points
    for tb in (1.0, 1.2, 1.7):
        assert np.min(np.abs(res.time_s - tb)) < 1e-12
