"""A cold ``needle-id fit`` starts its workers while the dataset check runs; a rerun starts none early."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

import needle_id.pipeline.executor as executor_mod
import needle_id.pipeline.fit as fit_mod
from needle_id.errors import StageError
from needle_id.pipeline.executor import SyncExecutor
from needle_id.pipeline.runner import Stage

DEMO = Path(__file__).resolve().parents[1] / "datasets" / "demo-gelatin"


class _Recording(SyncExecutor):
    made: list["_Recording"] = []

    def __init__(self) -> None:
        self.started = threading.Event()
        self.start_thread: str | None = None
        self.closed = False
        _Recording.made.append(self)

    def start(self) -> "_Recording":
        self.start_thread = threading.current_thread().name
        self.started.set()
        return self

    def close(self) -> None:
        self.closed = True


@pytest.fixture
def recording(monkeypatch):
    _Recording.made = []
    monkeypatch.setattr(executor_mod, "make_executor", lambda workers=None, scheduler=None, **kw: _Recording())
    return _Recording


def _check_stage(seen: dict, errors: list[dict]):
    def check(ds) -> Stage:
        def run(ctx) -> dict:
            made = _Recording.made
            # the workers start while the check runs (in another thread): wait for it
            seen["overlap"] = bool(made) and made[-1].started.wait(5.0)
            seen["check_thread"] = threading.current_thread().name
            return dict(errors=errors, warnings=[], text="checked")
        return Stage("dataset-check", run, inputs=(ds.root / "manifest.toml",), code=("needle_id.data",))
    return check


def test_cold_run_starts_workers_during_the_check_and_a_rerun_does_not(recording, monkeypatch, tmp_path):
    seen: dict = {}
    # a fatal validation error: no stage runs, so the test stays fast
    monkeypatch.setattr(fit_mod, "check_stage", _check_stage(seen, [dict(file="x.csv", message="broken",
                                                                          experiment=None)]))
    ex = fit_mod.execute(DEMO, None, tmp_path / "out", workers=2)
    assert any("broken" in w for w in ex.warnings)
    (first,) = recording.made
    assert seen["overlap"] and first.start_thread == threading.main_thread().name
    assert seen["check_thread"] != threading.main_thread().name
    assert first.closed
    # the check is cached now: the executor is made lazily after it and not started early
    seen.clear()
    fit_mod.execute(DEMO, None, tmp_path / "out", workers=2)
    assert "overlap" not in seen                    # cached: the check did not run
    assert len(recording.made) == 2 and recording.made[1].start_thread is None and recording.made[1].closed


def test_a_failing_check_closes_the_early_executor(recording, monkeypatch, tmp_path):
    def broken(ds) -> Stage:
        def run(ctx) -> dict:
            raise ValueError("cannot read the manifest")
        return Stage("dataset-check", run, inputs=(ds.root / "manifest.toml",), code=("needle_id.data",))

    monkeypatch.setattr(fit_mod, "check_stage", broken)
    with pytest.raises(StageError, match="cannot read the manifest"):
        fit_mod.execute(DEMO, None, tmp_path / "out", workers=2)
    (ex,) = recording.made
    assert ex.closed


def test_an_executor_given_by_the_caller_is_not_started_early(recording, monkeypatch, tmp_path):
    seen: dict = {}
    monkeypatch.setattr(fit_mod, "check_stage", _check_stage(seen, [dict(file="x.csv", message="broken",
                                                                          experiment=None)]))
    mine = SyncExecutor()
    fit_mod.execute(DEMO, None, tmp_path / "out", executor=mine)
    assert recording.made == [] and seen["overlap"] is False
