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
    # each stage runs once, a stage after the ones it reads; independent stages in any order (Dask decides)
    assert sorted(calls) == ["double", "other", "read"] and calls.index("read") < calls.index("double")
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


# --- issue 10: paths, content keys, code versions, typed results, tolerated failures ---------

def _file_stages(src):
    from needle_id.pipeline.stage_results import CameraResult

    def write(ctx):
        (ctx.out_dir / "sub").mkdir()
        (ctx.out_dir / "sub" / "data.txt").write_text(src.read_text())
        return CameraResult("sub/data.txt", 0.1, 0.2)

    def read(ctx):
        res = ctx.upstream["write"]
        assert isinstance(res, CameraResult)
        return {"text": ctx.upstream_file("write", res.file).read_text()}

    return [Stage("write", write, inputs=(src,)), Stage("read", read, depends_on=("write",))]


def test_results_name_files_relative_to_their_stage_and_work_from_any_cwd(tmp_path, monkeypatch):
    src = tmp_path / "in.txt"
    src.write_text("hello")
    out = tmp_path / "run"                      # absolute
    (tmp_path / "a").mkdir()
    (tmp_path / "b").mkdir()
    monkeypatch.chdir(tmp_path / "a")
    first = run_stages(_file_stages(src), out)
    assert first["read"].result == {"text": "hello"}
    stored = json.loads((out / "stages" / "write" / "stage.json").read_text())["result"]
    assert stored == {"type": "camera", "schema": 1,
                      "data": {"file": "sub/data.txt", "mm_per_px": 0.1, "reprojection_error_px": 0.2}}
    monkeypatch.chdir(tmp_path / "b")
    second = run_stages(_file_stages(src), out)
    assert {o.status for o in second.values()} == {"cached"}
    assert second["write"].result == first["write"].result          # same object in memory and on disk
    moved = tmp_path / "moved"
    out.rename(moved)                                                # the output folder can move
    third = run_stages(_file_stages(src) + [Stage("again", lambda ctx: {"t": ctx.upstream_file(
        "write", ctx.upstream["write"].file).read_text()}, depends_on=("write",))], moved)
    assert third["write"].status == "cached" and third["again"].result == {"t": "hello"}


def test_cache_keys_on_content_not_path(tmp_path):
    a, b = tmp_path / "x" / "in.txt", tmp_path / "y" / "other-name.txt"
    for p in (a, b):
        p.parent.mkdir()
        p.write_text("same bytes")
    calls = []

    def st(src):
        def f(ctx):
            calls.append(1)
            return {"ok": True}
        return [Stage("s", f, inputs=(src,))]

    run_stages(st(a), tmp_path / "run")
    assert run_stages(st(b), tmp_path / "run")["s"].status == "cached" and len(calls) == 1
    b.write_text("other bytes")
    assert run_stages(st(b), tmp_path / "run")["s"].status == "done" and len(calls) == 2


def test_stale_schema_recomputes(tmp_path):
    src = tmp_path / "in.txt"
    src.write_text("v")
    out = tmp_path / "run"
    run_stages(_file_stages(src), out)
    meta = out / "stages" / "write" / "stage.json"
    d = json.loads(meta.read_text())
    d["result"]["schema"] = 0                          # written by another version of the class
    meta.write_text(json.dumps(d))
    again = run_stages(_file_stages(src), out)
    assert again["write"].status == "done" and again["read"].result == {"text": "v"}


def test_tolerated_upstream_failure_runs_the_stage_without_it(tmp_path):
    def bad(ctx):
        raise ValueError("broken video")

    seen = {}

    def agg(ctx):
        seen.update(ctx.upstream)
        return {"n": len(ctx.upstream)}

    out = run_stages([Stage("a", lambda ctx: {"a": 1}), Stage("b", bad),
                      Stage("c", agg, depends_on=("a", "b"), tolerate=("b",)),
                      Stage("d", agg, depends_on=("b",))], tmp_path / "r")
    assert out["c"].status == "done" and set(seen) == {"a"}
    assert out["d"].status == "skipped" and "upstream stage(s) b (failed)" in out["d"].message


def _fake_package(tmp_path):
    """A tiny package: sub/a imports sub/b at the top and c inside a function."""
    pkg = tmp_path / "needle_id"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "a.py").write_text("from . import b\n\ndef f():\n    from needle_id import c\n")
    (pkg / "sub" / "b.py").write_text("x = 1\n")
    (pkg / "c.py").write_text("y = 1\n")
    return pkg


def test_stage_code_version_follows_its_modules(tmp_path, monkeypatch):
    """The key hashes the declared modules and what they import, not the whole package."""
    from needle_id.pipeline import cache

    pkg = _fake_package(tmp_path)
    (pkg / "report.py").write_text("z = 1\n")
    monkeypatch.setattr(cache, "_PKG_ROOT", pkg)
    cache.module_closure.cache_clear()
    cache.code_fingerprint.cache_clear()
    assert cache.module_closure(("needle_id.sub.a",)) == (
        "needle_id", "needle_id.c", "needle_id.sub", "needle_id.sub.a", "needle_id.sub.b")
    k0 = cache.stage_key("s", "1", {}, [], {}, code=("needle_id.sub.a",))
    (pkg / "report.py").write_text("z = 2  # a typo fixed in a module the stage does not use\n")
    cache.code_fingerprint.cache_clear()
    assert cache.stage_key("s", "1", {}, [], {}, code=("needle_id.sub.a",)) == k0
    (pkg / "c.py").write_text("y = 2\n")                       # imported inside a function
    cache.code_fingerprint.cache_clear()
    assert cache.stage_key("s", "1", {}, [], {}, code=("needle_id.sub.a",)) != k0
    cache.module_closure.cache_clear()
    cache.code_fingerprint.cache_clear()


def test_fit_stages_declare_code_that_exists():
    """Each stage's code version covers what it runs and leaves out reports and the runner."""
    from needle_id.pipeline.cache import code_fingerprint, module_closure
    from needle_id.pipeline.stages import STAGE_CODE

    for name, entries in STAGE_CODE.items():
        assert code_fingerprint(tuple(entries))                      # every entry resolves
        closure = module_closure(tuple(m for m in entries if ":" not in m))
        assert "needle_id.reports.fit_report" not in closure, name
        assert "needle_id.pipeline.runner" not in closure and "needle_id.api" not in closure, name
    assert not any(m.startswith("needle_id.reports") for m in module_closure(STAGE_CODE["track"]))
    assert "needle_id.tracking.tip" in module_closure(STAGE_CODE["track"])
    assert "needle_id.data.loaders" in module_closure(STAGE_CODE["track"])


def test_every_stage_result_round_trips_through_json():
    import dataclasses

    from needle_id.io.atomic import to_jsonable
    from needle_id.params import tissue_preset
    from needle_id.pipeline.results import RESULT_TYPES, decode_result, encode_result
    from needle_id.pipeline.stage_results import (CameraResult, CuttingResult, FinalFitResult, FrictionResult,
                                                  RelaxationResult, TrackResult, ValidationResult)

    t = tissue_preset("gelatin")
    samples = [FrictionResult(t.friction, 0.01, {"parameters": {}}),
               RelaxationResult({"K_s_N_m2": {"value": 1.0, "min": 0.5, "max": 2.0}}, None, [0.1], [0.05]),
               CuttingResult({"K_I0_Pa_sqrt_m": 6e3}, {}, 0.02, 6e4, "manifest"),
               CameraResult("calibration.json", 0.1, 0.3),
               TrackResult("ins-1", 10, 9, "track/tip_track.csv", 0.01, None),
               FinalFitResult({"rmse_m": 2e-4}, {"stiffness_Ks_N_m2": 1.5e5}, {"stiffness_Ks_N_m2": None},
                              {"stiffness_Ks_N_m2": [1.4e5, 1.6e5]}, t, ["v10"], [], {"ins-2": "stage failed"}),
               ValidationResult([], [], [], 0.1, 0.2, [], {}, curves=[{"condition": "v10"}])]
    names = {type(s).RESULT_NAME for s in samples}
    assert names == {"friction", "relaxation", "cutting", "camera", "track", "final-fit", "validation"}
    assert names <= set(RESULT_TYPES)
    for s in samples:
        back = decode_result(json.loads(json.dumps(to_jsonable(encode_result(s)))))
        assert type(back) is type(s)
        assert dataclasses.asdict(back) == dataclasses.asdict(s)
    assert decode_result({"plain": 1}) == {"plain": 1}                # untyped results pass through
    with pytest.raises(ValueError, match="unknown stage result type"):
        decode_result({"type": "nope", "schema": 1, "data": {}})


def test_code_imports_index_is_reused_and_follows_file_contents(tmp_path, monkeypatch):
    """The import statements found by parsing are kept on disk by content hash (issue 12: a rerun
    parses nothing); an edited file is parsed again, and a broken index only means parsing."""
    from needle_id.pipeline import cache

    pkg = _fake_package(tmp_path)
    monkeypatch.setattr(cache, "_PKG_ROOT", pkg)
    monkeypatch.setenv("NEEDLE_ID_CACHE_DIR", str(tmp_path / "index"))
    monkeypatch.setattr(cache, "_INDEX", cache._ImportIndex())
    closure = ("needle_id", "needle_id.c", "needle_id.sub", "needle_id.sub.a", "needle_id.sub.b")
    cache.module_closure.cache_clear()
    assert cache.module_closure(("needle_id.sub.a",)) == closure
    cache.code_fingerprint.cache_clear()
    cache.code_fingerprint(("needle_id.sub.a",))              # writes the index
    assert (tmp_path / "index" / "code-imports-1.json").is_file()

    def no_parse(*args):
        raise AssertionError("parsed although the index has this file")

    parse = cache._raw_imports
    monkeypatch.setattr(cache, "_raw_imports", no_parse)
    monkeypatch.setattr(cache, "_INDEX", cache._ImportIndex())  # a new process: reads the index
    cache.module_closure.cache_clear()
    cache._found_imports.cache_clear()
    assert cache.module_closure(("needle_id.sub.a",)) == closure
    (pkg / "sub" / "a.py").write_text("from . import b\n")    # edited: its old entry does not apply
    cache.module_closure.cache_clear()
    with pytest.raises(AssertionError, match="parsed although"):
        cache.module_closure(("needle_id.sub.a",))
    monkeypatch.setattr(cache, "_raw_imports", parse)
    (tmp_path / "index" / "code-imports-1.json").write_text("{not json")
    monkeypatch.setattr(cache, "_INDEX", cache._ImportIndex())
    cache.module_closure.cache_clear()
    assert cache.module_closure(("needle_id.sub.a",)) == (
        "needle_id", "needle_id.sub", "needle_id.sub.a", "needle_id.sub.b")
    cache.module_closure.cache_clear()
    cache.code_fingerprint.cache_clear()
