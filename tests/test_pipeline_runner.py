"""The stage runner: caching, invalidation, failure isolation, atomic stage folders."""

from __future__ import annotations

import json

import pytest

from needle_id.pipeline import Stage, run_stages


def _stages(tmp_path, calls, fail=False):
    src = tmp_path / "in.txt"

    def read(ctx):
        calls.append("read")
        (ctx.out_dir / "copy.txt").write_text(src.read_text())
        return {"n": len(src.read_text())}

    def double(ctx):
        calls.append("double")
        if fail:
            raise ValueError("bad number")
        return {"n2": 2 * ctx.upstream["read"]["n"]}

    def other(ctx):
        calls.append("other")
        return {"k": ctx.settings["k"]}

    return [Stage("double", double, depends_on=("read",)),
            Stage("read", read, inputs=(src,), describe=str(src)),
            Stage("other", other, settings={"k": 3})]


def test_runs_in_order_and_reuses_finished_stages(tmp_path):
    (tmp_path / "in.txt").write_text("abc")
    calls = []
    out = run_stages(_stages(tmp_path, calls), tmp_path / "run")
    assert calls == ["read", "double", "other"]
    assert out["double"].result == {"n2": 6}
    assert (tmp_path / "run/stages/read/copy.txt").read_text() == "abc"
    calls.clear()
    out = run_stages(_stages(tmp_path, calls), tmp_path / "run")
    assert calls == [] and {o.status for o in out.values()} == {"cached"}
    (tmp_path / "in.txt").write_text("abcd")          # input change invalidates read and double
    out = run_stages(_stages(tmp_path, calls), tmp_path / "run")
    assert calls == ["read", "double"]
    assert out["double"].result == {"n2": 8} and out["other"].status == "cached"


def test_failure_is_isolated_and_named(tmp_path):
    (tmp_path / "in.txt").write_text("abc")
    calls = []
    stages = _stages(tmp_path, calls, fail=True)
    stages.append(Stage("after", lambda ctx: {}, depends_on=("double",)))
    out = run_stages(stages, tmp_path / "run")
    assert out["double"].status == "failed"
    assert "stage 'double' failed" in out["double"].message and "bad number" in out["double"].message
    assert out["after"].status == "skipped"
    assert out["other"].status == "done" and out["read"].status == "done"
    assert not (tmp_path / "run/stages/double").exists()       # nothing half-written
    assert not list((tmp_path / "run/stages").glob(".double*"))
    meta = json.loads((tmp_path / "run/stages/read/stage.json").read_text())
    assert meta["result"] == {"n": 3}


def test_missing_input_and_cycles(tmp_path):
    out = run_stages([Stage("a", lambda c: {}, inputs=(tmp_path / "nope.csv",))], tmp_path / "r")
    assert out["a"].status == "failed" and "nope.csv" in out["a"].message
    from needle_id.errors import StageError

    with pytest.raises(StageError, match="cycle"):
        run_stages([Stage("a", lambda c: {}, depends_on=("b",)),
                    Stage("b", lambda c: {}, depends_on=("a",))], tmp_path / "r2")
