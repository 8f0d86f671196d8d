"""Tests of the planar kinematic bicycle model (needle_id.model.bicycle)."""

from __future__ import annotations

import dataclasses

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest
from scipy.integrate import solve_ivp

from needle_id.model.bicycle import BicycleFit, bicycle_deflection, fit_bicycle

KAPPA = 2.0  # 1/m, a typical bevel-tip curvature (radius 0.5 m)
DEPTH = np.linspace(0.0, 0.12, 61)  # 0..120 mm every 2 mm
NOISE = 0.05e-3  # 0.05 mm


def _ode_in_x(x_eval, kappa, rotations):
    """Fine numeric integration of y(x), theta(x) for l2 = 0 (dy/dx = tan, dtheta/dx = c/cos)."""
    edges = np.concatenate(([0.0], rotations, [x_eval[-1]]))
    state, sign, out = np.zeros(2), 1.0, []
    for a, b in zip(edges[:-1], edges[1:]):
        c = sign * kappa
        sol = solve_ivp(lambda _, s: [np.tan(s[1]), c / np.cos(s[1])], (a, b), state,
                        method="DOP853", rtol=1e-13, atol=1e-16, dense_output=True)
        pts = x_eval[(x_eval >= a) & ((x_eval < b) | (b == x_eval[-1]))]
        out.append(sol.sol(pts)[0])
        state, sign = sol.y[:, -1], -sign
    return np.concatenate(out)


def _ode_in_s(kappa, rotations, l2, s_end):
    """Integrate the rear wheel in arc length; flip at tip depth events; return tip x, y."""
    def tip(st):
        return st[0] + l2 * np.cos(st[2]), st[1] + l2 * np.sin(st[2])

    state, s0, sign, xs, ys = np.array([-l2, 0.0, 0.0]), 0.0, 1.0, [], []
    for d in list(rotations) + [None]:
        c = sign * kappa
        event = (lambda _, st, d=d: tip(st)[0] - d) if d is not None else None
        if event is not None:
            event.terminal = True
        sol = solve_ivp(lambda _, st: [np.cos(st[2]), np.sin(st[2]), c], (s0, s_end), state,
                        method="DOP853", rtol=1e-13, atol=1e-16, dense_output=True,
                        events=event)
        s = np.linspace(s0, sol.t[-1], 200)
        tx, ty = tip(sol.sol(s))
        xs.append(tx)
        ys.append(ty)
        state, s0, sign = sol.y[:, -1], sol.t[-1], -sign
    return np.concatenate(xs), np.concatenate(ys)


def _synthetic(seed, kappa=KAPPA, rotations=(), l2=0.0):
    rng = np.random.default_rng(seed)
    clean = bicycle_deflection(DEPTH, kappa, rotations, l2)
    return clean + rng.normal(0.0, NOISE, DEPTH.size)


# --- geometry -------------------------------------------------------------------------

def test_circle_limit_exact():
    x = np.linspace(0.05, 0.475, 50)  # kappa x in [0.1, 0.95]
    u = KAPPA * x
    expected = (1.0 - np.sqrt(1.0 - u ** 2)) / KAPPA
    np.testing.assert_allclose(bicycle_deflection(x, KAPPA), expected, rtol=1e-12, atol=0)
    # Cancellation-free form of the same circle, valid down to tiny kappa x.
    x = np.geomspace(1e-6, 0.45, 80)
    u = KAPPA * x
    stable = u ** 2 / (1.0 + np.sqrt(1.0 - u ** 2)) / KAPPA
    np.testing.assert_allclose(bicycle_deflection(x, KAPPA), stable, rtol=1e-12, atol=0)


def test_small_curvature_is_parabola():
    x = np.linspace(1e-3, 0.1, 50)
    kappa = 1e-3
    ratio = bicycle_deflection(x, kappa) / (kappa * x ** 2 / 2)
    # y = kappa x^2/2 * (1 + (kappa x)^2 / 4 + ...)
    np.testing.assert_allclose(ratio - 1.0, (kappa * x) ** 2 / 4, rtol=1e-3, atol=1e-14)
    assert np.max(np.abs(ratio - 1.0)) < 1e-8
    assert np.all(bicycle_deflection(x, 0.0, (0.05,), 0.01) == 0.0)


def test_depth_zero_and_shape():
    assert bicycle_deflection(0.0, KAPPA, (0.04,), 0.01) == 0.0
    out = bicycle_deflection(np.full((2, 3), 0.03), KAPPA)
    assert out.shape == (2, 3)
    # Order of the query depths does not matter.
    x = np.array([0.1, 0.02, 0.07, 0.04])
    order = np.argsort(x)
    shuffled = bicycle_deflection(x, KAPPA, (0.04, 0.08))
    np.testing.assert_allclose(shuffled[order], bicycle_deflection(x[order], KAPPA, (0.04, 0.08)))


def test_rotation_matches_ode_in_depth():
    rotations = (0.04, 0.08)
    x = np.linspace(0.0, 0.12, 241)
    np.testing.assert_allclose(bicycle_deflection(x, KAPPA, rotations),
                               _ode_in_x(x, KAPPA, np.array(rotations)), rtol=0, atol=1e-12)


def test_rotation_slope_continuous_curvature_flips():
    d, h = 0.05, 1e-5
    y = lambda xx: bicycle_deflection(np.asarray(xx), KAPPA, (d,))  # noqa: E731
    left = (y(d) - y(d - h)) / h
    right = (y(d + h) - y(d)) / h
    assert abs(right - left) < 3 * KAPPA * h  # only the O(kappa h) difference-quotient error
    theta = np.arcsin(KAPPA * d)
    assert left == pytest.approx(np.tan(theta), abs=2 * KAPPA * h)
    second = lambda xc: (y(xc + h) - 2 * y(xc) + y(xc - h)) / h ** 2  # noqa: E731
    assert second(d - 3 * h) == pytest.approx(KAPPA / np.cos(theta) ** 3, rel=1e-3)
    assert second(d + 3 * h) == pytest.approx(-KAPPA / np.cos(theta) ** 3, rel=1e-3)


def test_tip_offset_no_rotation_is_concentric_circle():
    l2, x = 0.01, np.linspace(0.0, 0.3, 40)
    y = bicycle_deflection(x, KAPPA, (), l2)
    radius = 1.0 / KAPPA
    np.testing.assert_allclose((x + l2) ** 2 + (y - radius) ** 2, radius ** 2 + l2 ** 2,
                               rtol=1e-13)
    # The heading is 0 at depth 0, but the tip path starts with slope kappa * l2.
    h = 1e-7
    assert bicycle_deflection(h, KAPPA, (), l2) / h == pytest.approx(KAPPA * l2, rel=1e-4)


@pytest.mark.parametrize("l2", [0.0, 0.005, 0.02])
def test_depth_inversion_matches_arc_length_ode(l2):
    rotations = (0.04, 0.08)
    tx, ty = _ode_in_s(KAPPA, rotations, l2, s_end=0.13)
    assert np.all(np.diff(tx) >= 0)
    np.testing.assert_allclose(bicycle_deflection(tx, KAPPA, rotations, l2), ty,
                               rtol=0, atol=1e-11)


@pytest.mark.parametrize("rotations, l2", [((), 0.0), ((0.04, 0.08), 0.0), ((0.03,), 0.01)])
def test_curvature_sign_symmetry(rotations, l2):
    x = np.linspace(0.0, 0.12, 37)
    pos = bicycle_deflection(x, KAPPA, rotations, l2)
    np.testing.assert_allclose(bicycle_deflection(x, -KAPPA, rotations, l2), -pos,
                               rtol=0, atol=1e-15)
    assert np.max(np.abs(pos)) > 1e-3


def test_unreachable_depth_raises():
    with pytest.raises(ValueError, match="curvature_1_m"):
        bicycle_deflection(0.6, KAPPA)  # kappa x = 1.2: the needle has turned back
    with pytest.raises(ValueError, match="turns back"):
        bicycle_deflection([0.1, 0.55], KAPPA, (0.6,))
    # Depths before the turning point stay valid even if a later rotation is unreachable.
    assert bicycle_deflection(0.1, KAPPA, (0.6,)) == pytest.approx(bicycle_deflection(0.1, KAPPA))


# --- fitting --------------------------------------------------------------------------

@pytest.mark.parametrize("rotations", [(), (0.04, 0.08)])
def test_fit_recovers_curvature(rotations):
    fit = fit_bicycle(DEPTH, _synthetic(1, rotations=rotations), rotations)
    assert fit.curvature_1_m == pytest.approx(KAPPA, rel=0.01)
    assert abs(fit.curvature_1_m - KAPPA) < 3 * fit.curvature_stderr_1_m
    assert 0.7 * NOISE < fit.rmse_m < 1.3 * NOISE
    assert fit.max_error_m >= fit.rmse_m
    assert fit.final_deflection_m == pytest.approx(
        bicycle_deflection(DEPTH[-1], fit.curvature_1_m, rotations))
    assert fit.n_points == DEPTH.size and fit.rotation_depths_m == rotations


@pytest.mark.parametrize("rotations", [(), (0.04, 0.08)])
def test_fit_stderr_is_calibrated(rotations):
    z = []
    for seed in range(100):
        fit = fit_bicycle(DEPTH, _synthetic(seed, rotations=rotations), rotations)
        z.append((fit.curvature_1_m - KAPPA) / fit.curvature_stderr_1_m)
    z = np.array(z)
    assert np.all(np.abs(z) < 4)
    assert np.mean(np.abs(z) < 3) >= 0.97
    assert 0.8 < np.std(z) < 1.2  # stderr neither inflated nor shrunk


def test_fit_tip_offset():
    rotations, l2 = (0.04, 0.08), 0.01
    fit = fit_bicycle(DEPTH, _synthetic(2, rotations=rotations, l2=l2), rotations,
                      fit_tip_offset=True)
    assert fit.curvature_1_m == pytest.approx(KAPPA, rel=0.01)
    assert abs(fit.tip_offset_m - l2) < 3 * fit.tip_offset_stderr_m
    assert 0.0 <= fit.tip_offset_m <= 0.05
    fixed = fit_bicycle(DEPTH, _synthetic(2, rotations=rotations, l2=l2), rotations,
                        tip_offset_m=l2)
    assert fixed.tip_offset_m == l2 and fixed.tip_offset_stderr_m is None
    assert fixed.curvature_1_m == pytest.approx(KAPPA, rel=0.01)


GOOD_Y = KAPPA * DEPTH ** 2 / 2


@pytest.mark.parametrize("kwargs, name", [
    (dict(depth_m=DEPTH[:-1]), "deflection_m"),
    (dict(depth_m=DEPTH[:-1]), "depth_m"),
    (dict(depth_m=DEPTH[:2], deflection_m=GOOD_Y[:2]), "depth_m"),
    (dict(depth_m=np.where(DEPTH == DEPTH[5], np.nan, DEPTH)), "depth_m"),
    (dict(deflection_m=np.where(DEPTH == DEPTH[5], np.inf, GOOD_Y)), "deflection_m"),
    (dict(depth_m=DEPTH[::-1]), "depth_m"),
    (dict(depth_m=np.r_[DEPTH[:10], DEPTH[9], DEPTH[11:]]), "depth_m"),
    (dict(depth_m=DEPTH - 0.01), "depth_m"),
    (dict(rotation_depths_m=(0.04, 0.2)), "rotation_depths_m"),
    (dict(rotation_depths_m=(0.08, 0.04)), "rotation_depths_m"),
    (dict(rotation_depths_m=(0.04, 0.04)), "rotation_depths_m"),
    (dict(rotation_depths_m=(np.nan,)), "rotation_depths_m"),
    (dict(tip_offset_m=-0.001), "tip_offset_m"),
    (dict(tip_offset_m=0.08, fit_tip_offset=True), "tip_offset_m"),
])
def test_fit_input_errors_name_the_argument(kwargs, name):
    args = dict(depth_m=DEPTH, deflection_m=GOOD_Y) | kwargs
    with pytest.raises(ValueError, match=name):
        fit_bicycle(**args)


def test_rotation_outside_late_start_range():
    x = DEPTH[10:]  # measurements start at 20 mm
    with pytest.raises(ValueError, match="rotation_depths_m"):
        fit_bicycle(x, KAPPA * x ** 2 / 2, (0.01,))


@pytest.mark.parametrize("args, name", [
    ((-0.01, KAPPA), "depth_m"),
    (([0.01, np.nan], KAPPA), "depth_m"),
    ((0.01, np.inf), "curvature_1_m"),
    ((0.01, KAPPA, (0.0,)), "rotation_depths_m"),
    ((0.01, KAPPA, (0.05, 0.02)), "rotation_depths_m"),
    ((0.01, KAPPA, (), -0.1), "tip_offset_m"),
])
def test_deflection_input_errors_name_the_argument(args, name):
    with pytest.raises(ValueError, match=name):
        bicycle_deflection(*args)


# --- result object --------------------------------------------------------------------

@pytest.fixture(scope="module")
def fit() -> BicycleFit:
    return fit_bicycle(DEPTH, _synthetic(3, rotations=(0.04, 0.08)), (0.04, 0.08))


def test_fit_is_frozen_and_predicts(fit):
    with pytest.raises(dataclasses.FrozenInstanceError):
        fit.curvature_1_m = 1.0  # type: ignore[misc]
    assert isinstance(fit.depth_m, tuple) and len(fit.deflection_m) == fit.n_points
    np.testing.assert_allclose(fit.predict(DEPTH),
                               bicycle_deflection(DEPTH, fit.curvature_1_m, (0.04, 0.08)))
    s = fit.summary()
    assert s["curvature_1_m"] == fit.curvature_1_m and s["n_points"] == DEPTH.size
    assert set(s) >= {"curvature_stderr_1_m", "tip_offset_m", "rmse_m", "max_error_m",
                      "final_deflection_m"}


def test_to_pandas(fit):
    df = fit.to_pandas()
    assert list(df.columns) == ["depth_mm", "measured_deflection_mm",
                                "bicycle_deflection_mm", "residual_mm"]
    assert len(df) == fit.n_points
    np.testing.assert_allclose(df["depth_mm"], DEPTH * 1e3)
    np.testing.assert_allclose(df["residual_mm"],
                               df["measured_deflection_mm"] - df["bicycle_deflection_mm"])
    assert np.sqrt(np.mean(df["residual_mm"] ** 2)) == pytest.approx(fit.rmse_m * 1e3)


def test_plot_returns_axes(fit):
    from matplotlib.axes import Axes
    from matplotlib.figure import Figure

    ax = fit.plot()
    assert isinstance(ax, Axes)
    assert len(ax.lines) >= 2 + 2  # measured, model, two rotation markers
    given = Figure().add_subplot()
    assert fit.plot(ax=given) is given
