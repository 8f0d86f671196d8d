"""Virtual rig: synthetic raw datasets with known truth (needle_id.data.rig)."""

from __future__ import annotations

import gzip
import io
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import tomllib

from needle_id.data.rig import load_truth, synthesize_dataset
from needle_id.data.rig.camera import Camera
from needle_id.data.rig.protocol import experiment_specs
from needle_id.data.rig.synth import simulate_experiment, trial_tissue
from needle_id.errors import ParameterError

ROOT = Path(__file__).resolve().parents[1]
DEMO = ROOT / "datasets" / "demo-gelatin"
DEMO_TRUTH = ROOT / "datasets" / "truth" / "demo-gelatin.toml"

TINY = """
name = "tiny"
[protocol]
insertion_depth_mm = 30.0
pre_s = 1.0
post_s = 0.3
[protocol.friction]
trials = 1
duration_s = 5.0
amplitude_mm = 4.0
mean_depth_mm = 12.0
[protocol.cutting]
velocities_mm_s = [20.0]
trials = 1
depth_mm = 15.0
[protocol.relaxation]
depths_mm = [5.0]
hold_s = 2.0
[[protocol.insertions]]
velocity_mm_s = 20.0
rotations_mm = [15.0]
repeats = 1
[board]
n_poses = 2
"""


def _csv(path: Path) -> pd.DataFrame:
    return pd.read_csv(path, compression="gzip" if path.suffix == ".gz" else None)


@pytest.fixture(scope="module")
def tiny(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("rig")
    truth = base / "tiny.toml"
    truth.write_text(TINY)
    calls: list[tuple[str, int, int]] = []
    return {"truth": truth,
            "a": synthesize_dataset(truth, base / "a", seed=1, progress=lambda *c: calls.append(c)),
            "progress": calls,
            "b": synthesize_dataset(truth, base / "b", seed=1),
            "c": synthesize_dataset(truth, base / "c", seed=2)}


def test_synth_reports_progress_per_experiment(tiny) -> None:
    calls = tiny["progress"]
    assert [c[1] for c in calls] == list(range(1, len(calls) + 1))       # one call per experiment, in order
    assert all(c[2] == len(calls) for c in calls) and len(calls) >= 4
    assert len({c[0] for c in calls}) == len(calls)                      # each names its experiment


def _csvs(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*.csv.gz"))}


def test_same_seed_gives_identical_csvs(tiny: dict[str, Path]) -> None:
    a, b, c = _csvs(tiny["a"]), _csvs(tiny["b"]), _csvs(tiny["c"])
    assert len(a) == 8 and a.keys() == b.keys() == c.keys()
    assert a == b
    for name in a:
        if not name.endswith("frame_times.csv.gz"):      # frame times are deterministic
            assert a[name] != c[name], name


def test_truth_written_and_not_referenced(tiny: dict[str, Path]) -> None:
    root = tiny["a"]
    truth = tomllib.loads((root / "truth.toml").read_text())
    assert truth["seed"] == 1 and truth["package_version"]
    assert truth["tissue"]["K_I0_Pa_sqrt_m"] == 6000.0
    assert {t["id"] for t in truth["generated"]["trials"]} >= {"friction-1", "cut-v20-t1"}
    text = (root / "manifest.toml").read_text()
    assert "truth.toml" not in text
    manifest = tomllib.loads(text)
    files = [f for e in manifest["experiments"] for f in e["files"].values()]
    assert all("truth" not in f for f in files)
    # the written truth reads back to the same resolved truth
    assert load_truth(root / "truth.toml") == load_truth(tiny["truth"])


def test_ft_noise_on_static_segment(tiny: dict[str, Path]) -> None:
    truth = load_truth(tiny["truth"])
    ft = _csv(tiny["a"] / "friction" / "friction-1_ft.csv.gz")
    static = ft[ft.time_s < 0.95 * truth.protocol.pre_s]
    for col in ("Fx_N", "Fy_N", "Fz_N"):
        assert static[col].std() == pytest.approx(truth.ft.force_noise_N, rel=0.3), col
    for col in ("Mx_Nm", "My_Nm", "Mz_Nm"):
        assert static[col].std() == pytest.approx(truth.ft.torque_noise_Nm, rel=0.3), col
    assert np.allclose(np.diff(ft.time_s), 1e-3)
    lsb = truth.ft.force_resolution_N
    assert np.allclose(ft.Fx_N / lsb, np.round(ft.Fx_N / lsb), atol=1e-6)


def test_encoder_is_quantised(tiny: dict[str, Path]) -> None:
    truth = load_truth(tiny["truth"])
    rob = _csv(tiny["a"] / "cutting" / "cut-v20-t1_robot.csv.gz")
    q = rob.position_mm / truth.encoder.resolution_mm
    assert np.allclose(q, np.round(q), atol=1e-6)
    assert np.allclose(np.diff(rob.time_s), 1.0 / truth.encoder.sample_rate_Hz)
    assert rob.position_mm.iloc[-1] == pytest.approx(15.0, abs=0.005)
    moving = rob[(rob.position_mm > 3) & (rob.position_mm < 12)]
    assert moving.velocity_mm_s.mean() == pytest.approx(20.0, rel=0.02)
    ins = _csv(tiny["a"] / "insertion" / "ins-v20-rot15-r1" / "robot.csv.gz")
    assert set(np.unique(ins.rotation_deg)) == {0.0, 180.0}
    t_rot = ins.time_s[ins.rotation_deg.diff() > 0].iloc[0]
    assert np.interp(t_rot, ins.time_s, ins.position_mm) == pytest.approx(15.0, abs=0.05)


def _sample_line(img: np.ndarray, p0: np.ndarray, direction: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    pts = p0[None, :] + offsets[:, None] * direction[None, :]
    mx = pts[:, 0].astype(np.float32).reshape(1, -1)
    my = pts[:, 1].astype(np.float32).reshape(1, -1)
    return cv2.remap(img.astype(np.float32), mx, my, cv2.INTER_LINEAR).ravel()


def test_frame_shows_needle_at_projected_tip_and_clock_offset(tiny: dict[str, Path]) -> None:
    root = tiny["a"]
    truth = load_truth(tiny["truth"])
    spec = next(s for s in experiment_specs(truth) if s.kind == "insertion")
    times = _csv(root / spec.files["frame_times"])
    cam = truth.camera
    assert (times.frame == np.arange(len(times))).all()
    # camera-clock times are multiples of the frame period, shifted by the offset from the DAQ clock
    k = np.round(times.time_s * cam.fps)
    assert np.allclose(times.time_s, k / cam.fps, atol=1e-6)
    assert times.time_s.iloc[0] >= cam.clock_offset_s - 1e-9
    _, _, res, _ = simulate_experiment(truth, spec, trial_tissue(truth, 1, spec.id))
    camera = Camera.from_truth(cam)
    cap = cv2.VideoCapture(str(root / spec.files["frames"]))
    frames = []
    while True:
        ok, f = cap.read()
        if not ok:
            break
        frames.append(cv2.cvtColor(f, cv2.COLOR_BGR2GRAY) if f.ndim == 3 else f)
    cap.release()
    assert len(frames) == len(times)
    e, d = np.array(cam.entry_point_mm), np.array(cam.insertion_direction)
    n = np.array([-d[1], d[0]])

    def tip_px(t_daq: float, back_mm: float = 0.0) -> np.ndarray:
        x = np.interp(t_daq, res.time_s, res.depth_m)
        w = res.shape(np.array([res.modes.length_m - 1e-3 * back_mm]), t_daq)[0]
        return camera.project((e + (1e3 * x - back_mm) * d + 1e3 * w * n)[None, :])[0]

    checked = 0
    for i in (len(times) // 2, len(times) // 2 + 5, len(times) - 8):
        t_daq = float(times.time_s.iloc[i]) - cam.clock_offset_s
        img = frames[i]
        tip, back = tip_px(t_daq), tip_px(t_daq, 3.0)
        axis = (tip - back) / np.linalg.norm(tip - back)
        # along the needle axis: the half-level crossing is the tip
        off = np.linspace(-20, 20, 401)
        prof = _sample_line(img, tip, axis, off)
        dark, light = np.median(prof[off < -8]), np.median(prof[off > 8])
        half = 0.5 * (dark + light)
        j = np.flatnonzero((prof[:-1] < half) & (prof[1:] >= half))
        j = j[np.argmin(np.abs(off[j]))]
        cross = off[j] + (half - prof[j]) / (prof[j + 1] - prof[j]) * (off[1] - off[0])
        assert abs(cross) < 1.0, (i, cross)
        # across the needle 2 mm behind the tip: the darkness centroid is the centre line
        mid = tip_px(t_daq, 2.0)
        across = np.array([-axis[1], axis[0]])
        off2 = np.linspace(-15, 15, 301)
        p2 = _sample_line(img, mid, across, off2)
        wgt = np.clip(np.median(p2[np.abs(off2) > 10]) - p2, 0, None)
        wgt[np.abs(off2) > 9] = 0
        assert abs(np.sum(wgt * off2) / np.sum(wgt)) < 1.0, i
        # the same frame is far off if the clock offset is ignored (the test can see the offset)
        assert np.linalg.norm(tip_px(t_daq + cam.clock_offset_s) - tip) > 5.0
        checked += 1
    assert checked == 3


def test_unknown_truth_key_is_an_error(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("[camera]\nfsp = 30.0\n")
    with pytest.raises(ParameterError, match="fsp"):
        load_truth(bad)


def test_demo_dataset_complete_and_small() -> None:
    assert DEMO.is_dir(), "regenerate: needle-id dataset synth --truth datasets/truth/demo-gelatin.toml " \
                          "--out datasets/demo-gelatin --seed 1"
    size = sum(p.stat().st_size for p in DEMO.rglob("*") if p.is_file())
    assert size < 25e6, f"demo dataset is {size / 1e6:.1f} MB"
    manifest = tomllib.loads((DEMO / "manifest.toml").read_text())
    assert manifest["schema_version"] == 1
    ids = [e["id"] for e in manifest["experiments"]]
    specs = experiment_specs(load_truth(DEMO_TRUTH))
    assert ids == [s.id for s in specs]
    kinds = {s.kind for s in specs}
    assert kinds == {"friction", "cutting", "relaxation", "insertion", "calibration"}
    assert sum(s.kind == "cutting" for s in specs) >= 30
    for e in manifest["experiments"]:
        for f in e["files"].values():
            assert (DEMO / f).exists(), f
    truth = tomllib.loads((DEMO / "truth.toml").read_text())
    assert truth["seed"] == 1
    try:
        from needle_id.data import validate_dataset
    except ImportError:  # pragma: no cover - the loaders are another module
        return
    report = validate_dataset(DEMO)
    assert not report.errors, report.format()


@pytest.mark.slow
def test_demo_dataset_regenerates_byte_identically(tmp_path: Path) -> None:
    """The committed CSVs of the demo are what the demo truth and seed 1 give (subset: order-free seeds)."""
    text = DEMO_TRUTH.read_text()
    head, _, _ = text.partition("[[protocol.insertions]]")
    head = head.replace("calibration = true", "calibration = false")
    head = head.replace("trials = 1\nf_start_Hz", "trials = 0\nf_start_Hz")
    head = head.replace("velocities_mm_s = [5.0, 9.0, 13.0, 16.0, 20.0, 24.0, 28.0, 32.0, 36.0, 40.0]",
                        "velocities_mm_s = [40.0]")
    head += "\n[[protocol.insertions]]\nvelocity_mm_s = 50.0\nrepeats = 1\n"
    sub = tmp_path / "sub.toml"
    sub.write_text(head)
    out = synthesize_dataset(sub, tmp_path / "out", seed=1)
    new = _csvs(out)
    assert len(new) >= 10
    for name, data in new.items():
        assert (DEMO / name).read_bytes() == data, name
    with gzip.open(io.BytesIO(new["insertion/ins-v50-r1/ft.csv.gz"])) as fh:
        assert fh.readline().decode().strip() == "time_s,Fx_N,Fy_N,Fz_N,Mx_Nm,My_Nm,Mz_Nm"
