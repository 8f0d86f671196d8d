"""Tests of needle_id.data: manifest, CSV readers, frames, Dataset/Experiment (read-only).

``build_dataset`` writes a small valid dataset (also used by test_data_validation.py);
each defect test breaks one thing in a fresh copy and checks that the error
names the file and the problem.
"""

from __future__ import annotations

import gzip
import hashlib
import shutil
import warnings
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from needle_id.data import Dataset, FrameSource, open_dataset, read_manifest, read_table
from needle_id.errors import DatasetError, DataWarning
from needle_id.params import NeedleParams, TemplateParams

MANIFEST = """\
schema_version = 1
name = "tiny"
description = "test dataset"

[phantom]
tissue = "gelatin"
youngs_modulus_Pa = 59900.0

[needle]
preset = "brachytherapy-18G"

[template]
stiffness_N_m = 1.0e8
length_m = 0.02
distance_m = 0.005

[camera]
calibration = "calib"
entry_point_mm = [20.0, 40.0]
insertion_direction = [1.0, 0.0]

[[experiments]]
id = "friction-1"
kind = "friction"
files = { ft = "friction/friction-1_ft.csv", robot = "friction/friction-1_robot.csv" }
settings = { f_start_Hz = 0.05, f_end_Hz = 0.2, duration_s = 2.0, amplitude_mm = 4.0, mean_depth_mm = 5.0 }

[[experiments]]
id = "cut-v05-t1"
kind = "cutting"
files = { ft = "cutting/cut_ft.csv", robot = "cutting/cut_robot.csv" }
settings = { velocity_mm_s = 5.0, depth_mm = 8.0, trial = 1, needle_length_mm = 60.0 }

[[experiments]]
id = "relax-d05"
kind = "relaxation"
files = { force = "relaxation/relax-d05.csv" }
settings = { depth_mm = 5.0, velocity_mm_s = 10.0, hold_s = 1.0, indenter = "flat" }

[[experiments]]
id = "ins-png"
kind = "insertion"
files = { ft = "insertion/ins-png/ft.csv", robot = "insertion/ins-png/robot.csv", frames = "insertion/ins-png/frames", frame_times = "insertion/ins-png/frame_times.csv" }
settings = { velocity_mm_s = 5.0, depth_mm = 9.0, rotations_mm = [5.0], template = false, repeat = 1 }

[[experiments]]
id = "ins-avi"
kind = "insertion"
files = { ft = "insertion/ins-avi/ft.csv", robot = "insertion/ins-avi/robot.csv", frames = "insertion/ins-avi/frames.avi", frame_times = "insertion/ins-avi/frame_times.csv" }
settings = { velocity_mm_s = 5.0, depth_mm = 9.0, rotations_mm = [], template = true, repeat = 2 }

[[experiments]]
id = "calib"
kind = "calibration"
files = { images = "calibration" }
settings = { board = "checkerboard", inner_corners = [9, 6], square_mm = 10.0, plane_image = "board-00.png" }
"""

N_FRAMES = 10
FRAME_SHAPE = (72, 96)


def _write_csv(path: Path, df: pd.DataFrame) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    df.to_csv(path, index=False, float_format="%.6f")


def ft_table(seed: int = 0, duration_s: float = 2.0) -> pd.DataFrame:
    """1 kHz force/torque: no offset before contact at 0.3 s, small noise, no saturation."""
    rng = np.random.default_rng(seed)
    t = np.arange(int(round(duration_s * 1000))) / 1000.0
    noise = lambda: 1e-3 * rng.standard_normal(t.size)
    fx = np.where(t > 0.3, 0.5 * (t - 0.3), 0.0) + noise()
    return pd.DataFrame(dict(time_s=t, Fx_N=fx, Fy_N=0.05 * np.sin(t) + noise(), Fz_N=noise(),
                             Mx_Nm=1e-2 * noise(), My_Nm=1e-2 * noise(), Mz_Nm=0.01 * t + noise()))


def robot_table(duration_s: float = 2.0) -> pd.DataFrame:
    """500 Hz robot log."""
    t = np.arange(int(round(duration_s * 500))) / 500.0
    return pd.DataFrame(dict(time_s=t, position_mm=5.0 * t, velocity_mm_s=np.full_like(t, 5.0),
                             rotation_deg=np.where(t > 1.0, 180.0, 0.0)))


def frame(i: int) -> np.ndarray:
    """A gray test frame (no pixel at 255)."""
    img = np.tile(np.linspace(20, 200, FRAME_SHAPE[1]).astype(np.uint8), (FRAME_SHAPE[0], 1))
    img[30:34, : 4 + 8 * i] = 10
    return img


def checkerboard(cols: int = 10, rows: int = 7, square: int = 8, border: int = 8) -> np.ndarray:
    """A checkerboard with (cols-1) x (rows-1) inner corners; white is 230, not 255."""
    board = ((np.indices((rows, cols)).sum(axis=0) % 2) * 200 + 30).astype(np.uint8)
    board = np.kron(board, np.ones((square, square), np.uint8))
    return np.pad(board, border, constant_values=230)


def build_dataset(root: Path) -> Path:
    """Write the valid test dataset into ``root`` and return it."""
    root.mkdir(parents=True, exist_ok=True)
    (root / "manifest.toml").write_text(MANIFEST)
    for i, (ft, robot) in enumerate((("friction/friction-1_ft.csv", "friction/friction-1_robot.csv"),
                                     ("cutting/cut_ft.csv", "cutting/cut_robot.csv"),
                                     ("insertion/ins-png/ft.csv", "insertion/ins-png/robot.csv"),
                                     ("insertion/ins-avi/ft.csv", "insertion/ins-avi/robot.csv"))):
        _write_csv(root / ft, ft_table(seed=i))
        _write_csv(root / robot, robot_table())
    t = np.arange(2000) / 1000.0
    force = np.where(t < 0.5, t / 0.5, np.exp(-(t - 0.5))) * 0.8
    force += 1e-3 * np.random.default_rng(9).standard_normal(t.size)
    _write_csv(root / "relaxation/relax-d05.csv",
               pd.DataFrame(dict(time_s=t, indenter_position_mm=np.minimum(t, 0.5) * 10.0, force_N=force)))
    times = pd.DataFrame(dict(frame=np.arange(N_FRAMES), time_s=0.05 + 0.1 * np.arange(N_FRAMES)))
    for name in ("ins-png", "ins-avi"):
        _write_csv(root / f"insertion/{name}/frame_times.csv", times)
    frames = root / "insertion/ins-png/frames"
    frames.mkdir(parents=True)
    for i in range(N_FRAMES):
        cv2.imwrite(str(frames / f"frame-{i:03d}.png"), frame(i))
    writer = cv2.VideoWriter(str(root / "insertion/ins-avi/frames.avi"), cv2.VideoWriter_fourcc(*"MJPG"), 10.0,
                             (FRAME_SHAPE[1], FRAME_SHAPE[0]), isColor=False)
    for i in range(N_FRAMES):
        writer.write(frame(i))
    writer.release()
    (root / "calibration").mkdir()
    board = checkerboard()
    for i in range(3):
        cv2.imwrite(str(root / f"calibration/board-{i:02d}.png"), np.roll(board, 3 * i, axis=1))
    return root


@pytest.fixture(scope="session")
def template_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The valid dataset, built once per session (copy it before changing anything)."""
    return build_dataset(tmp_path_factory.mktemp("template") / "tiny")


@pytest.fixture
def dataset(template_dataset: Path, tmp_path: Path) -> Path:
    """A fresh copy of the valid dataset."""
    return Path(shutil.copytree(template_dataset, tmp_path / "tiny"))


def edit_csv(path: Path, change: Callable[[list[str]], list[str]]) -> None:
    """Apply ``change`` to the lines of a text file."""
    path.write_text("\n".join(change(path.read_text().splitlines())) + "\n")


def edit_manifest(root: Path, old: str, new: str) -> None:
    """Replace one (unique) piece of the manifest text."""
    text = (root / "manifest.toml").read_text()
    assert text.count(old) == 1, old
    (root / "manifest.toml").write_text(text.replace(old, new))


def snapshot(root: Path) -> dict[str, tuple[float, str]]:
    """mtime and SHA-256 of every file and folder below ``root``."""
    out = {}
    for p in sorted(root.rglob("*")):
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else "dir"
        out[str(p.relative_to(root))] = (p.stat().st_mtime_ns, digest)
    out["."] = (root.stat().st_mtime_ns, "dir")
    return out


def load_everything(ds: Dataset) -> None:
    """Call every loader of every experiment."""
    for exp in ds.experiments():
        for key, loader in (("ft", exp.load_ft), ("robot", exp.load_robot), ("force", exp.load_force),
                            ("frame_times", exp.frame_times)):
            if key in exp.files:
                loader()
        if "frames" in exp.files:
            for _ in exp.open_frames():
                pass
        if "images" in exp.files:
            exp.images()
            exp.plane_image()


# ---------------------------------------------------------------- valid data
def test_valid_dataset_api(dataset: Path) -> None:
    with warnings.catch_warnings():
        warnings.simplefilter("error", DataWarning)
        ds = open_dataset(dataset)
        assert ds.name == "tiny" and ds.root == dataset.absolute()
        assert isinstance(ds.needle(), NeedleParams) and ds.needle().name == "brachytherapy-18G"
        assert ds.template() == TemplateParams(1e8, 0.02, 0.005)
        assert ds.phantom == dict(tissue="gelatin", description=None, youngs_modulus_Pa=59900.0,
                                  poisson_ratio=None)
        assert [e.id for e in ds.experiments(kind="insertion")] == ["ins-png", "ins-avi"]
        exp = ds.experiment("ins-png")
        assert exp.settings["rotations_mm"] == (5.0,) and exp.settings["template"] is False
        assert exp.files["ft"] == dataset.absolute() / "insertion/ins-png/ft.csv"
        ft = exp.load_ft()
        assert list(ft.columns) == ["time_s", "Fx_N", "Fy_N", "Fz_N", "Mx_Nm", "My_Nm", "Mz_Nm"]
        assert len(ft) == 2000 and ft.dtypes.eq(np.float64).all()
        assert list(exp.load_robot().columns) == ["time_s", "position_mm", "velocity_mm_s", "rotation_deg"]
        times = exp.frame_times()
        assert list(times.columns) == ["frame", "time_s"] and times["frame"].dtype == np.int64
        assert list(ds.experiment("relax-d05").load_force().columns) == [
            "time_s", "indenter_position_mm", "force_N"]
        for name in ("ins-png", "ins-avi"):
            src = ds.experiment(name).open_frames()
            assert len(src) == N_FRAMES and src.shape == FRAME_SHAPE
            got = list(src)
            assert [i for i, _ in got] == list(range(N_FRAMES))
            assert all(img.dtype == np.uint8 and img.shape == FRAME_SHAPE for _, img in got)
            assert np.abs(got[3][1].astype(int) - frame(3)).mean() < 5
            assert np.abs(src.read(7).astype(int) - frame(7)).mean() < 5
        calib = ds.calibration()
        assert calib is not None and [p.name for p in calib.images()] == [
            "board-00.png", "board-01.png", "board-02.png"]
        assert calib.plane_image().name == "board-00.png"


def test_gzip_csv(dataset: Path) -> None:
    src = dataset / "relaxation/relax-d05.csv"
    (dataset / "relaxation/relax-d05.csv.gz").write_bytes(gzip.compress(src.read_bytes()))
    src.unlink()
    edit_manifest(dataset, '"relaxation/relax-d05.csv"', '"relaxation/relax-d05.csv.gz"')
    df = open_dataset(dataset).experiment("relax-d05").load_force()
    assert len(df) == 2000


def test_needle_fields_instead_of_preset(dataset: Path) -> None:
    edit_manifest(dataset, 'preset = "brachytherapy-18G"',
                  "youngs_modulus_Pa = 2e11\nlength_m = 0.2\ndensity_kg_m3 = 8000\nouter_radius_m = 6.3e-4")
    needle = open_dataset(dataset).needle()
    assert needle.length_m == 0.2 and needle.inner_radius_m == 0.0


def test_read_only(dataset: Path) -> None:
    before = snapshot(dataset)
    from needle_id.data import validate_dataset

    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        load_everything(open_dataset(dataset))
        assert validate_dataset(dataset).ok
    assert snapshot(dataset) == before


# ---------------------------------------------------------------- CSV defects
FT = "insertion/ins-png/ft.csv"


def _ft_error(dataset: Path, change: Callable[[list[str]], list[str]], path: str = FT) -> str:
    edit_csv(dataset / path, change)
    with pytest.raises(DatasetError) as info:
        load_everything(open_dataset(dataset))
    message = str(info.value)
    assert str(dataset / path) in message, message
    return message


def _set(lines: list[str], row: int, col: int, value: str) -> list[str]:
    fields = lines[row].split(",")
    fields[col] = value
    lines[row] = ",".join(fields)
    return lines


def test_missing_column(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: [",".join(x.split(",")[:3] + x.split(",")[4:]) for x in ls])
    assert "missing column 'Fz_N'" in msg


def test_unknown_column(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: [ls[0] + ",Fq_N"] + [x + ",0.0" for x in ls[1:]])
    assert "unknown column 'Fq_N'" in msg


def test_column_without_unit(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: [ls[0].replace("Fx_N", "Fx")] + ls[1:])
    assert "column 'Fx' has no unit suffix" in msg and "Fx_N" in msg


def test_nan(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: _set(ls, 5, 2, "nan"))
    assert "row 5 (line 6), column Fy_N: NaN" in msg


def test_inf(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: _set(ls, 7, 4, "inf"))
    assert "row 7 (line 8), column Mx_Nm" in msg and "finite" in msg


def test_unparsable_number(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: _set(ls, 12, 1, "abc"))
    assert "row 12 (line 13), column Fx_N: cannot parse 'abc'" in msg


def test_non_monotonic_time(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: _set(ls, 101, 0, "0.098500"))
    assert "row 101 (line 102)" in msg and "smaller than the previous" in msg


def test_duplicated_time(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: _set(ls, 101, 0, "0.099000"))
    assert "row 101 (line 102): duplicated time_s = 0.099" in msg


def test_sampling_gap(dataset: Path) -> None:
    msg = _ft_error(dataset, lambda ls: ls[:501] + ls[601:])
    assert "sampling gap of 0.101 s after time_s = 0.499" in msg


def test_empty_file_and_header_only(dataset: Path) -> None:
    assert "empty file" in _ft_error(dataset, lambda ls: [])
    assert "header only" in _ft_error(dataset, lambda ls: ["time_s,Fx_N,Fy_N,Fz_N,Mx_Nm,My_Nm,Mz_Nm"])


def test_missing_file(dataset: Path) -> None:
    (dataset / "cutting/cut_robot.csv").unlink()
    with pytest.raises(DatasetError, match=r"cut_robot\.csv: file not found .*experiments\[1\]\.files\.robot"):
        open_dataset(dataset)


def test_frame_numbering(dataset: Path) -> None:
    path = "insertion/ins-avi/frame_times.csv"
    msg = _ft_error(dataset, lambda ls: _set(ls, 4, 0, "1"), path=path)
    assert "row 4 (line 5): frame = 1 is smaller than the previous 2" in msg
    msg = _ft_error(dataset, lambda ls: _set(ls, 4, 0, "3.5"), path=path)
    assert "row 4 (line 5): frame = 3.5 is not a camera frame number" in msg


def test_frame_times_may_skip_camera_frames(dataset: Path) -> None:
    times = pd.DataFrame(dict(frame=[9, 24, 39, 54, 99, 114, 129, 144, 300, 315],
                              time_s=np.array([9, 24, 39, 54, 99, 114, 129, 144, 300, 315]) / 60.0))
    _write_csv(dataset / "insertion/ins-avi/frame_times.csv", times)
    assert list(open_dataset(dataset).experiment("ins-avi").frame_times()["frame"])[:2] == [9, 24]


# ---------------------------------------------------------------- CSV warnings
def test_saturation_warning(dataset: Path) -> None:
    df = ft_table(seed=2)
    df.loc[800:850, "Fy_N"] = -2.0
    _write_csv(dataset / FT, df)
    with pytest.warns(DataWarning, match=r"ft\.csv: channel Fy_N sits at its maximum \|value\| 2 for 51"):
        open_dataset(dataset).experiment("ins-png").load_ft()


def test_offset_warning(dataset: Path) -> None:
    df = ft_table(seed=2)
    df["Fx_N"] += 0.08
    _write_csv(dataset / FT, df)
    with pytest.warns(DataWarning, match=r"ft\.csv: mean Fx_N over the first 0\.2 s is 0\.0[78]\d* N"):
        read_table(dataset / FT, "ft")


# ---------------------------------------------------------------- frame defects
def _frames_error(dataset: Path, exp_id: str) -> str:
    with pytest.raises(DatasetError) as info:
        for _ in open_dataset(dataset).experiment(exp_id).open_frames():
            pass
    return str(info.value)


def test_unreadable_image(dataset: Path) -> None:
    bad = dataset / "insertion/ins-png/frames/frame-004.png"
    bad.write_bytes(b"this is not a png" * 20)
    msg = _frames_error(dataset, "ins-png")
    assert str(bad) in msg and "unreadable image" in msg


def test_truncated_video(dataset: Path) -> None:
    video = dataset / "insertion/ins-avi/frames.avi"
    data = video.read_bytes()
    video.write_bytes(data[: len(data) // 2])
    msg = _frames_error(dataset, "ins-avi")
    assert str(video) in msg and ("truncated" in msg or "cannot open video" in msg)


def test_frames_of_different_sizes(dataset: Path) -> None:
    odd = dataset / "insertion/ins-png/frames/frame-006.png"
    cv2.imwrite(str(odd), np.zeros((50, 96), np.uint8))
    msg = _frames_error(dataset, "ins-png")
    assert str(odd) in msg and "different sizes" in msg and "96x50" in msg


def test_empty_frame_folder(dataset: Path) -> None:
    for p in (dataset / "insertion/ins-png/frames").iterdir():
        p.unlink()
    assert "empty folder" in _frames_error(dataset, "ins-png")


def test_frame_count_mismatch(dataset: Path) -> None:
    (dataset / "insertion/ins-png/frames/frame-009.png").unlink()
    msg = _frames_error(dataset, "ins-png")
    assert "frames" in msg and "9 frames, but frame_times.csv has 10 rows" in msg


def test_clipped_frame_warning(dataset: Path) -> None:
    img = frame(2)
    img[:10, :] = 255
    cv2.imwrite(str(dataset / "insertion/ins-png/frames/frame-002.png"), img)
    with pytest.warns(DataWarning, match=r"frame-002\.png: frame 2: 13\.9% of the pixels at 255"):
        list(FrameSource(dataset / "insertion/ins-png/frames"))


# ---------------------------------------------------------------- manifest defects
def _manifest_error(dataset: Path, old: str, new: str) -> str:
    edit_manifest(dataset, old, new)
    with pytest.raises(DatasetError) as info:
        open_dataset(dataset)
    message = str(info.value)
    assert str(dataset / "manifest.toml") in message, message
    return message


def test_manifest_wrong_type(dataset: Path) -> None:
    msg = _manifest_error(dataset, "velocity_mm_s = 5.0, depth_mm = 8.0", 'velocity_mm_s = "fast", depth_mm = 8.0')
    assert "experiments[1].settings.velocity_mm_s: must be a finite number > 0, got 'fast' (str)" in msg


def test_manifest_wrong_types_elsewhere(dataset: Path) -> None:
    assert "template.length_m" in _manifest_error(dataset, "length_m = 0.02", 'length_m = "2 cm"')
    edit_manifest(dataset, 'length_m = "2 cm"', "length_m = 0.02")
    assert "experiments[3].settings.template: must be true or false" in _manifest_error(
        dataset, "template = false", "template = 0")


def test_missing_required_setting(dataset: Path) -> None:
    msg = _manifest_error(dataset, "hold_s = 1.0, ", "")
    assert "experiments[2].settings: missing required setting 'hold_s'" in msg


def test_unknown_kind(dataset: Path) -> None:
    msg = _manifest_error(dataset, 'kind = "relaxation"', 'kind = "creep"')
    assert "experiments[2].kind: unknown experiment kind 'creep'" in msg


def test_duplicate_id(dataset: Path) -> None:
    msg = _manifest_error(dataset, 'id = "cut-v05-t1"', 'id = "friction-1"')
    assert "experiments[1].id: duplicate experiment id 'friction-1'" in msg


def test_path_outside_dataset(dataset: Path) -> None:
    msg = _manifest_error(dataset, '"relaxation/relax-d05.csv"', '"../relax-d05.csv"')
    assert "experiments[2].files.force" in msg and "outside the dataset folder" in msg


def test_unknown_needle_preset_and_calibration_id(dataset: Path) -> None:
    assert "needle.preset: unknown needle preset" in _manifest_error(
        dataset, '"brachytherapy-18G"', '"18G-unknown"')
    edit_manifest(dataset, '"18G-unknown"', '"brachytherapy-18G"')
    assert "camera.calibration: 'calib2'" in _manifest_error(dataset, 'calibration = "calib"',
                                                             'calibration = "calib2"')


def test_lenient_manifest_collects_all(dataset: Path) -> None:
    edit_manifest(dataset, 'kind = "relaxation"', 'kind = "creep"')
    edit_manifest(dataset, "trial = 1", "trial = 1.5")
    errors: list[DatasetError] = []
    manifest = read_manifest(dataset, errors=errors)
    assert len(errors) == 2
    assert [e.id for e in manifest.experiments] == ["friction-1", "ins-png", "ins-avi", "calib"]
