"""The shape check: AMIRo camera reader, chord frame, settled model shape, joint fit.

Tests that read the real folder skip when it is absent; the thorough fit tests are slow-marked.
"""

from __future__ import annotations

import math
import warnings

import numpy as np
import pytest

from _real import REAL
from needle_id.errors import DatasetError, ImplausibleForceWarning, ParameterError
from needle_id.identify.shape.camera import (DEPTHS_MM, EXPERIMENT, NEEDLE_DIR, CameraShape,
                                             camera_shape_from_points, read_arclengths, read_camera_shape,
                                             read_fbg_fit, read_needle_length)
from needle_id.identify.shape.compare import ShapeFitter, chord_deviation, correlation_length
from needle_id.identify.shape.model import ShapeModel, ShapeParams, stepped_shapes

AMIRO = REAL / "amiro-fbg-needle"
needs_amiro = pytest.mark.skipif(not (AMIRO / EXPERIMENT).is_dir(),
                                 reason=f"real AMIRo shapes not found at {AMIRO} (set NEEDLE_ID_REAL)")


@pytest.fixture(autouse=True)
def _no_force_warning():
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", ImplausibleForceWarning)
        yield


# ---- reader and frame -----------------------------------------------------------------------

def _arc_points(R=0.2, theta=0.4, n=300, seed=0):
    """A circular arc (radius R, angle theta) turned and moved into 3-D, base first."""
    a = np.linspace(0.0, theta, n)
    p = np.stack([R * np.sin(a), R * (1 - np.cos(a)), np.zeros(n)], axis=1)
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return p @ q.T + np.array([0.1, -0.05, 0.3])


def test_arc_geometry_matches_the_analytic_circle():
    R, th = 0.2, 0.4
    c = camera_shape_from_points(_arc_points(R, th), 0.08)
    assert c.arc_length_m == pytest.approx(R * th, rel=1e-5)
    assert c.max_deflection_m == pytest.approx(R * (1 - math.cos(th / 2)), rel=1e-4)
    assert c.w_m.max() > 0 and c.w_m.min() > -1e-12           # sign: positive side of the bend
    assert c.out_of_plane_rms_m < 1e-12
    assert c.u_m[0] == pytest.approx(R * th) and c.u_m[-1] == 0.0


def test_chord_deviation_is_the_parabola_sag_and_ignores_rigid_rotation():
    x = np.linspace(0, 0.08, 201)
    w = 3.0 * x ** 2
    d = chord_deviation(x, w)
    # vertical sag a L^2 / 4 at mid-span, measured perpendicular to the chord of slope a L
    assert np.max(np.abs(d)) == pytest.approx(3.0 * 0.08 ** 2 / 4 / math.hypot(1, 3.0 * 0.08), rel=1e-4)
    ang = 0.05
    c, sn = math.cos(ang), math.sin(ang)                   # rotated and shifted: same deviation
    d2 = chord_deviation(c * x - sn * w + 0.02, sn * x + c * w + 0.01)
    assert np.allclose(d, d2, atol=1e-12)


def test_correlation_length_of_white_and_smooth_residuals():
    rng = np.random.default_rng(1)
    assert correlation_length(rng.normal(size=2000)) < 1.3
    smooth = np.convolve(rng.normal(size=20050), np.ones(50) / 50, "valid")
    assert 40 < correlation_length(smooth) < 65          # a 50-point moving average: tau_int = 50
    e = rng.normal(size=20000)                            # AR(1), phi 0.9: tau_int = (1 + phi) / (1 - phi) = 19
    ar = np.empty_like(e)
    ar[0] = e[0]
    for i in range(1, e.size):
        ar[i] = 0.9 * ar[i - 1] + e[i]
    assert 14 < correlation_length(ar) < 24              # the windowed estimate is biased low by a few %


def test_bad_files_name_the_file(tmp_path):
    stop = tmp_path / EXPERIMENT / "Insertion1" / "75"
    stop.mkdir(parents=True)
    with pytest.raises(DatasetError, match="left-right_3d-pts.txt.*not found"):
        read_camera_shape(tmp_path, 75)
    (stop / "left-right_3d-pts.txt").write_text("1 2 3 1\n4 five 6 1\n")
    with pytest.raises(DatasetError, match="left-right_3d-pts.txt"):
        read_camera_shape(tmp_path, 75)
    (stop / "left-right_3d-pts.txt").write_text("\n".join("%g 0 0 2" % i for i in range(20)))
    with pytest.raises(DatasetError, match="homogeneous"):
        read_camera_shape(tmp_path, 75)
    (stop / "FBGdata_3d-params.txt").write_text("a,b\n1,2\n")
    with pytest.raises(DatasetError, match="FBGdata_3d-params.txt.*header"):
        read_fbg_fit(tmp_path, 1, 75)
    (stop / "Jig-Camera-Comp_arclengths-mm.txt").write_text("L,FBG,Camera\n75,75\n")
    with pytest.raises(DatasetError, match="Jig-Camera-Comp.*columns"):
        read_arclengths(tmp_path, 75)
    (tmp_path / NEEDLE_DIR / "needle_params.json").write_text('{"width": 3}')
    with pytest.raises(DatasetError, match="needle_params.json.*length"):
        read_needle_length(tmp_path)


@needs_amiro
def test_real_arc_length_matches_the_published_camera_arc_length():
    for L in DEPTHS_MM:
        c = read_camera_shape(AMIRO, L)
        pub = read_arclengths(AMIRO, L)
        assert abs(c.arc_length_m - pub["Camera"]) < 0.5e-3
        assert c.arc_length_m < pub["L"]                       # only the visible part
        assert c.out_of_plane_rms_m < 0.5e-3                   # single bend: nearly planar
    maxdev = [read_camera_shape(AMIRO, L).max_deflection_m for L in DEPTHS_MM]
    assert np.all(np.diff(maxdev) > 0)                         # bends more as it goes deeper


@needs_amiro
def test_real_fbg_fits_all_read_and_spread_between_holes():
    kc = np.array([[read_fbg_fit(AMIRO, i, L).kc_1_m for L in DEPTHS_MM] for i in range(1, 10)])
    assert kc.shape == (9, 4) and np.all(np.isfinite(kc)) and np.all(kc > 0)
    assert kc[:, -1].max() / kc[:, -1].min() > 1.5             # hole-to-hole spread is large
    assert read_needle_length(AMIRO) == pytest.approx(0.09)


# ---- model --------------------------------------------------------------------------------

def test_unsettled_hold_is_refused():
    m = ShapeModel(hold_tau=0.01)
    p = ShapeParams(3e4, 0.3)
    with pytest.raises(ParameterError, match="did not settle"):
        stepped_shapes(m, p, (0.075, 0.08), (np.array([0.05, 0.09]),) * 2, step_m=5e-4)


def test_fixed_grid_fit_model_agrees_with_finer_numerics():
    p = ShapeParams(3e4, 0.3)
    depths = (0.075, 0.09)
    xs = tuple(np.linspace(0.09 - d + 6e-3, 0.09, 100) for d in depths)
    coarse = stepped_shapes(ShapeModel(), p, depths, xs, step_m=2e-4)
    fine = stepped_shapes(ShapeModel(n_modes=8, tolerance_m=1e-7), p, depths, xs)
    for x, c, f in zip(xs, coarse, fine):
        dc, df = chord_deviation(x, c), chord_deviation(x, f)
        assert np.max(np.abs(df)) > 5e-5                       # the model does bend the needle
        assert np.max(np.abs(dc - df)) < 0.1 * np.max(np.abs(df))


@needs_amiro
def test_real_shapes_one_parameter_fit_beats_the_straight_needle():
    cams = tuple(read_camera_shape(AMIRO, L) for L in DEPTHS_MM)
    null = np.sqrt(np.mean(np.concatenate([c.w_m for c in cams]) ** 2))
    f = ShapeFitter(cams, step_m=5e-4).fit(ShapeParams(3e3, 0.5), ("F_c_N",), max_nfev=15)
    assert f.rms_m < 0.5 * null


# ---- thorough: synthetic recovery (no inverse crime) and the real joint fit -----------------

def _synthetic(truth: ShapeParams, sigma: float, seed: int) -> tuple[CameraShape, ...]:
    """Shapes from the adaptive solver with 8 modes and a tight tolerance, plus smooth noise."""
    rng = np.random.default_rng(seed)
    model = ShapeModel(n_modes=8, tolerance_m=1e-7)
    depths = tuple(1e-3 * L for L in DEPTHS_MM)
    xs = tuple(np.linspace(0.09 - d + 6e-3, 0.09, 200) for d in depths)
    ws = stepped_shapes(model, truth, depths, xs)
    out = []
    for d, x, w in zip(depths, xs, ws):
        noise = np.convolve(rng.normal(size=219), np.ones(20) / math.sqrt(20), "valid")[:200]
        dev = chord_deviation(x, w) + sigma * noise
        out.append(CameraShape(depth_m=d, s_m=x - x[0], w_m=np.sign(dev[np.argmax(np.abs(dev))]) * dev,
                               out_of_plane_m=np.zeros_like(x)))
    return tuple(out)


@pytest.mark.slow
def test_synthetic_shapes_recover_Ks_and_Fc_and_real_fit_beats_null():
    truth = ShapeParams(3e4, 0.4)
    fit = ShapeFitter(_synthetic(truth, 10e-6, 3), step_m=2e-4).fit(ShapeParams(1e4, 0.15))
    assert fit.params.K_s_N_m2 == pytest.approx(truth.K_s_N_m2, rel=0.2)
    assert fit.params.F_c_N == pytest.approx(truth.F_c_N, rel=0.2)
    assert fit.rms_m < 30e-6
    if (AMIRO / EXPERIMENT).is_dir():
        cams = tuple(read_camera_shape(AMIRO, L) for L in DEPTHS_MM)
        null = np.sqrt(np.mean(np.concatenate([c.w_m for c in cams]) ** 2))
        real = ShapeFitter(cams, step_m=2e-4).fit(ShapeParams(3e4, 0.5))
        assert real.rms_m < 0.25 * null


def test_cli_names_a_missing_root_and_reads_the_env_variable(tmp_path, monkeypatch, capsys):
    from needle_id.cli import main
    from needle_id.commands.shape import ROOT_ENV, shape_root

    assert main(["shape-check", str(tmp_path / "nope"), "--out", str(tmp_path / "out")]) == 2
    assert "nope: no such folder (given)" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()
    monkeypatch.setenv(ROOT_ENV, str(tmp_path))
    assert shape_root() == tmp_path
    with pytest.raises(DatasetError, match="needle_params.json"):   # an empty folder: the first file read
        from needle_id.identify.shape import analyse_shapes
        analyse_shapes(tmp_path)


def test_guide_holds_the_entry_and_settings_are_checked():
    with pytest.raises(ParameterError, match="guide_length_m"):
        ShapeModel(guide_length_m=-0.01)
    m = ShapeModel(guide_length_m=0.01)
    assert m.model_length_m == pytest.approx(0.101) and m.template().length_m == 0.01
    p = ShapeParams(3e4, 0.3)
    x = (np.array([0.101 - 0.075, 0.101]),)
    free = stepped_shapes(ShapeModel(), p, (0.075,), (np.array([0.015, 0.09]),), step_m=5e-4)[0]
    held = stepped_shapes(m, p, (0.075,), x, step_m=5e-4)[0]
    # the guide stops the 90 mm free needle swinging out as it enters: less deflection at the surface
    assert abs(held[0]) < 0.5 * abs(free[0])


def test_caveats_flag_large_deflection_bounds_and_open_intervals():
    """A fit whose model tip leaves the small-deflection range, or sits at a bound, is not backed."""
    from types import SimpleNamespace

    from needle_id.identify.shape.analysis import ShapeCheck
    from needle_id.identify.shape.compare import ShapeFit

    r = (np.zeros(10),)
    inside = ShapeFit(ShapeParams(3e4, 0.4), ("K_s_N_m2", "F_c_N"), r, 1, 0.0, 10, 5.0)
    at_bound = ShapeFit(ShapeParams(3e4, 5.0), ("K_s_N_m2", "F_c_N"), r, 1, 0.0, 10, 5.0)
    assert inside.at_bounds == () and at_bound.at_bounds == ("F_c_N",)

    def check(base, tip_m, interval):
        return ShapeCheck(shapes=(SimpleNamespace(depth_m=0.09),), model=ShapeModel(), null_rms_m=1e-3,
                          camera_sigma_m=2e-4, base=base, profile_ks=(), profile_sse_m2=(), profile_fc_N=(),
                          profile_tip_m=(), ks_interval=interval, extensions={}, cs_times10_rms_m=0.0,
                          tip_deflection_m=(tip_m,), kc={}, runtime_s=0.0)

    assert check(inside, 3e-3, (1e4, 1e5)).caveats() == ()
    c = check(at_bound, 27e-3, (None, 1e5)).caveats()
    assert len(c) == 3
    assert "27.0 mm off its insertion axis" in c[0] and "not phantom values" in c[0]
    assert "F_c_N at a search bound" in c[1]
    assert "open below" in c[2]
