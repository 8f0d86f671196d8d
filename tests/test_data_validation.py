"""Tests of needle_id.data.validate_dataset and the ``dataset`` command."""

from __future__ import annotations

import argparse
import importlib.util
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from test_data_loaders import (
    FRAME_SHAPE,
    N_FRAMES,
    _set,
    _write_csv,
    build_dataset,
    edit_csv,
    edit_manifest,
    frame,
    ft_table,
    snapshot,
)

from needle_id.commands.dataset import add_parsers
from needle_id.data import ValidationReport, validate_dataset
from needle_id.data.avi import avi_frame_chunks


@pytest.fixture(scope="session")
def template_dataset(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The valid dataset, built once per session."""
    return build_dataset(tmp_path_factory.mktemp("template-v") / "tiny")


@pytest.fixture
def dataset(template_dataset: Path, tmp_path: Path) -> Path:
    """A fresh copy of the valid dataset."""
    return Path(shutil.copytree(template_dataset, tmp_path / "tiny"))


def _run(argv: list[str]) -> int:
    parser = argparse.ArgumentParser(prog="needle-id")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(argv)
    return args.func(args)


def _files(issues) -> list[str]:
    return [i.file for i in issues]


def test_valid_dataset_report(dataset: Path) -> None:
    report = validate_dataset(dataset)
    assert isinstance(report, ValidationReport)
    assert report.ok and report.errors == () and report.warnings == (), report.format()
    assert report.name == "tiny"
    table = report.to_pandas()
    assert list(table["id"]) == ["friction-1", "cut-v05-t1", "relax-d05", "ins-png", "ins-avi", "calib"]
    ins = table.set_index("id").loc["ins-avi"]
    assert ins["rate_ft_Hz"] == pytest.approx(1000.0) and ins["rate_robot_Hz"] == pytest.approx(500.0)
    assert ins["rate_frame_times_Hz"] == pytest.approx(10.0) and ins["n_frames"] == N_FRAMES
    assert ins["duration_s"] == pytest.approx(1.999)
    assert table.set_index("id").loc["calib", "n_frames"] == 3
    assert "velocity_mm_s=5" in ins["settings"] and "template=True" in ins["settings"]
    text = report.format()
    assert "friction-1" in text and "ft 1000, robot 500" in text and text.splitlines()[-1].startswith("OK")


def test_collects_all_problems(dataset: Path) -> None:
    edit_csv(dataset / "friction/friction-1_ft.csv", lambda ls: _set(ls, 5, 2, "nan"))
    (dataset / "cutting/cut_robot.csv").unlink()
    edit_manifest(dataset, "hold_s = 1.0, ", "")
    edit_manifest(dataset, 'kind = "calibration"', 'kind = "calibrate"')
    video = dataset / "insertion/ins-avi/frames.avi"
    video.write_bytes(video.read_bytes()[: video.stat().st_size // 2])
    report = validate_dataset(dataset)
    assert not report.ok
    assert sorted(_files(report.errors)) == sorted([
        "friction/friction-1_ft.csv", "cutting/cut_robot.csv", "manifest.toml", "manifest.toml",
        "manifest.toml", "insertion/ins-avi/frames.avi"]), report.format()
    messages = "\n".join(f"{i.file}: {i.message}" for i in report.errors)
    assert "row 5 (line 6), column Fy_N: NaN" in messages
    assert "cut_robot.csv: file not found" in messages
    assert "experiments[2].settings: missing required setting 'hold_s'" in messages
    assert "experiments[5].kind: unknown experiment kind 'calibrate'" in messages
    assert "camera.calibration" in messages  # the calibration experiment is gone
    # the valid experiments are still summarised
    assert [s.id for s in report.experiments] == ["friction-1", "cut-v05-t1", "ins-png", "ins-avi"]
    assert report.experiments[2].n_errors == 0 and report.experiments[0].n_errors == 1


def test_frame_problems_found_without_decoding_everything(dataset: Path) -> None:
    frames = dataset / "insertion/ins-png/frames"
    (frames / "frame-004.png").write_bytes(b"\x00garbage" * 40)  # a middle frame: header check
    report = validate_dataset(dataset)
    assert _files(report.errors) == ["insertion/ins-png/frames/frame-004.png"]
    assert "unreadable image" in report.errors[0].message


def test_frames_of_different_sizes(dataset: Path) -> None:
    cv2.imwrite(str(dataset / "insertion/ins-png/frames/frame-005.png"), np.zeros((10, 96), np.uint8))
    report = validate_dataset(dataset)
    assert _files(report.errors) == ["insertion/ins-png/frames/frame-005.png"]
    assert "different sizes" in report.errors[0].message


def test_frame_count_mismatch(dataset: Path) -> None:
    edit_csv(dataset / "insertion/ins-avi/frame_times.csv", lambda ls: ls[:-2])
    report = validate_dataset(dataset)
    assert _files(report.errors) == ["insertion/ins-avi/frames.avi"]
    assert f"{N_FRAMES} frames, but frame_times.csv has {N_FRAMES - 2} rows" in report.errors[0].message


def test_warnings_recorded(dataset: Path) -> None:
    df = ft_table(seed=5)
    df.loc[300:400, "Mz_Nm"] = 0.5
    df["Fx_N"] -= 0.2
    _write_csv(dataset / "cutting/cut_ft.csv", df)
    img = frame(0)
    img[: FRAME_SHAPE[0] // 4] = 255
    cv2.imwrite(str(dataset / "insertion/ins-png/frames/frame-000.png"), img)
    report = validate_dataset(dataset)
    assert report.ok
    assert _files(report.warnings) == ["cutting/cut_ft.csv", "cutting/cut_ft.csv", "insertion/ins-png/frames"]
    text = report.format()
    assert "channel Mz_Nm sits at its maximum |value| 0.5 for 101 consecutive samples" in text
    assert "mean Fx_N over the first 0.2 s" in text
    assert "1 of 6 checked frame(s) clipped" in text


def test_unreadable_manifest(dataset: Path) -> None:
    (dataset / "manifest.toml").write_text("schema_version = 1\nname = [unclosed\n")
    report = validate_dataset(dataset)
    assert not report.ok and _files(report.errors) == ["manifest.toml"]
    assert "invalid TOML" in report.errors[0].message
    assert "INVALID" in report.format()


def test_validate_is_read_only(dataset: Path) -> None:
    edit_csv(dataset / "cutting/cut_ft.csv", lambda ls: _set(ls, 3, 1, "nan"))  # errors take other paths
    before = snapshot(dataset)
    assert not validate_dataset(dataset).ok
    assert snapshot(dataset) == before


def test_cli_validate(dataset: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert _run(["dataset", "validate", str(dataset)]) == 0
    out = capsys.readouterr().out
    assert "ins-avi" in out and out.strip().splitlines()[-1].startswith("OK: 6 experiment(s)")
    edit_csv(dataset / "insertion/ins-png/robot.csv", lambda ls: [ls[0].replace("rotation_deg", "rotation")] + ls[1:])
    assert _run(["dataset", "validate", str(dataset)]) == 2
    out = capsys.readouterr().out
    assert "insertion/ins-png/robot.csv: column 'rotation' has no unit suffix" in out
    assert out.strip().splitlines()[-1].startswith("INVALID")


@pytest.mark.skipif(importlib.util.find_spec("needle_id.data.rig") is None,
                    reason="needle_id.data.rig (virtual rig) not available yet")
def test_cli_synth_parses(tmp_path: Path) -> None:
    parser = argparse.ArgumentParser(prog="needle-id")
    add_parsers(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["dataset", "synth", "--truth", "t.toml", "--out", str(tmp_path / "o"),
                              "--seed", "3"])
    assert args.seed == 3 and args.truth == "t.toml"


def test_truncated_records_are_errors(dataset: Path) -> None:
    """A force CSV cut to half its rows, or a robot log that stops short of the protocol's
    depth, is reported with the file (issue 10)."""
    ft = dataset / "insertion/ins-avi/ft.csv"
    lines = ft.read_text().splitlines()
    ft.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    report = validate_dataset(dataset)
    assert not report.ok
    msg = {i.file: i.message for i in report.errors}
    assert "insertion/ins-avi/ft.csv" in msg and "truncated" in msg["insertion/ins-avi/ft.csv"]
    assert "robot log covers" in msg["insertion/ins-avi/ft.csv"]


def test_truncated_robot_log_against_the_protocol(dataset: Path) -> None:
    for name in ("cutting/cut_robot.csv", "cutting/cut_ft.csv"):
        p = dataset / name
        lines = p.read_text().splitlines()
        p.write_text("\n".join(lines[: len(lines) // 2]) + "\n")
    report = validate_dataset(dataset)
    msgs = [i.message for i in report.errors if i.file == "cutting/cut_robot.csv"]
    assert any("protocol's depth is 8 mm" in m for m in msgs), msgs
    assert any("protocol needs at least" in m for m in msgs), msgs


def test_missing_folder_is_named_as_such(tmp_path: Path) -> None:
    report = validate_dataset(tmp_path / "nowhere")
    assert not report.ok and "no such file or folder" in report.errors[0].message


def test_truncated_avi_found_from_its_chunks(dataset: Path) -> None:
    """A video cut inside its last frames is an error naming the file and the frame counts,
    found from the container's chunk headers (issue 12: the check decodes no middle frame)."""
    video = dataset / "insertion/ins-avi/frames.avi"
    full = avi_frame_chunks(video)
    cap = cv2.VideoCapture(str(video))
    assert full is not None and full.announced == full.complete == int(cap.get(cv2.CAP_PROP_FRAME_COUNT))
    cap.release()
    assert not full.truncated
    data = video.read_bytes()
    video.write_bytes(data[: int(0.9 * len(data))])
    cut = avi_frame_chunks(video)
    assert cut is not None and cut.truncated and cut.complete < cut.announced
    report = validate_dataset(dataset)
    assert _files(report.errors) == ["insertion/ins-avi/frames.avi"]
    assert f"truncated video: only {cut.complete} of {N_FRAMES} frames readable" in report.errors[0].message


def test_avi_chunks_only_for_plain_avi_files(tmp_path: Path) -> None:
    (tmp_path / "x.avi").write_bytes(b"RIFF\x10\x00\x00\x00WAVEfmt " + b"\x00" * 8)
    (tmp_path / "y.avi").write_bytes(b"not a video at all")
    assert avi_frame_chunks(tmp_path / "x.avi") is None and avi_frame_chunks(tmp_path / "y.avi") is None


def test_video_check_decodes_only_the_edge_frames(dataset: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The check reads (decodes) the first and last ``edge_frames`` of an AVI, not every frame."""
    import needle_id.data.validation as validation

    decoded: list[str] = []

    class Counting:
        def __init__(self, cap) -> None:
            self.cap = cap

        def __getattr__(self, name: str):
            if name in ("read", "grab"):
                decoded.append(name)
            return getattr(self.cap, name)

    capture = validation.FrameSource.capture
    monkeypatch.setattr(validation.FrameSource, "capture", lambda self: Counting(capture(self)))
    report = validation.validate_dataset(dataset, edge_frames=2)
    assert report.ok, report.format()
    assert decoded.count("grab") == 0 and decoded.count("read") <= 4 + 1   # (+1: FrameSource's first frame)
