"""``needle-id batch`` on a LocalCluster on loopback with 2 workers.

The orchestration is tested on small fake datasets whose stages are tiny
functions; the real chain (a synthesised rig dataset: tracking, force fits, final
fit, validation, the diagnosis with its candidates as inner tasks) runs on the
LocalCluster in the slow --diagnose test at the end.
"""

from __future__ import annotations

import json
import os
import signal
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path

import pandas as pd
import pytest

from needle_id.errors import DatasetError, NeedleIdError
from needle_id.pipeline import Stage
from needle_id.pipeline.batch import read_dataset_list, run_batch
from needle_id.pipeline.catalogue import read_catalogue
from needle_id.pipeline.executor import DaskExecutor

pytestmark = pytest.mark.timeout(300)


@dataclass(frozen=True)
class FakeDataset:
    name: str
    root: Path
    phantom: dict = field(default_factory=dict)


def _open(path) -> FakeDataset:
    root = Path(path).resolve()
    if not (root / "manifest.toml").is_file():
        raise DatasetError("manifest not found", path=root / "manifest.toml")
    return FakeDataset(root.name, root, {"tissue": (root / "manifest.toml").read_text().strip()})


def _read(ds: FakeDataset):
    def run(ctx):
        text = (ds.root / "data.txt").read_text().strip()
        try:
            return {"v": float(text)}
        except ValueError:
            raise ValueError(f"{ds.root / 'data.txt'}: not a number: {text!r}") from None
    return run


def _maybe_kill(ds: FakeDataset):
    def run(ctx):
        marker = ds.root / "kill-me"
        if marker.exists():
            marker.unlink()
            os.kill(os.getpid(), signal.SIGKILL)
        return {"v": 1.0}
    return run


def _fit(ctx):
    return {"k": ctx.upstream["read"]["v"] * 2 + ctx.upstream["extra"]["v"]}


def _build(ds, cfg, out_root):
    return [Stage("read", _read(ds), inputs=(ds.root / "data.txt",), describe=f"data of {ds.root}"),
            Stage("extra", _maybe_kill(ds)),
            Stage("fit", _fit, depends_on=("read", "extra"))]


def _finish(ds, cfg, out_dir, input_hash, commit, outcomes, diagnose=False, diagnose_pipeline=None):
    fit = outcomes["fit"]
    rows = [] if fit.result is None else [
        dict(dataset=ds.name, pipeline=cfg.name, parameter=p, kind="parameter", value=v, unit="-",
             identifiable=1, tissue=ds.phantom["tissue"], input_hash=input_hash, git_commit=commit)
        for p, v in (("k", fit.result["k"]), ("half_k", fit.result["k"] / 2))]
    (Path(out_dir) / "report.md").write_text(f"{ds.name}\n")
    out = dict(files={"report": str(Path(out_dir) / "report.md")}, rows=rows)
    if diagnose:
        out["diagnosis_error"] = f"diagnosis of '{ds.name}' failed: test"
    return out


@pytest.fixture()
def fake(monkeypatch, tmp_path):
    import needle_id.data
    import needle_id.pipeline.batch as batch
    import needle_id.pipeline.stages

    monkeypatch.setattr(needle_id.data, "open_dataset", _open)
    monkeypatch.setattr(needle_id.pipeline.stages, "build_stages", _build)
    monkeypatch.setattr(batch, "_finish", _finish)

    def make(name, value, tissue="gelatin"):
        d = tmp_path / "data" / name
        d.mkdir(parents=True)
        (d / "manifest.toml").write_text(tissue)
        (d / "data.txt").write_text(str(value))
        return d
    return make


def _statuses(run):
    return {d.name: {n: o.status for n, o in d.outcomes.items()} for d in run.datasets}


def test_three_datasets_one_broken_gives_two_results_and_one_clear_error(fake, cluster, tmp_path):
    dss = [fake("p1", 1.5), fake("p2", "oops"), fake("p3", 4.0, tissue="liver")]
    run = run_batch(dss, out=tmp_path / "out", executor=cluster, progress=False)
    ok = {d.name: d for d in run.datasets if d.ok}
    bad = [d for d in run.datasets if not d.ok]
    assert set(ok) == {"p1", "p3"} and len(bad) == 1 and bad[0].name == "p2"
    assert len(bad[0].errors) == 1
    err = bad[0].errors[0]
    assert "stage 'read' failed" in err and "p2" in err and "not a number: 'oops'" in err
    assert bad[0].outcomes["fit"].status == "skipped" and bad[0].outcomes["extra"].status == "done"
    cat = read_catalogue(run.catalogue)
    assert sorted(cat.dataset.unique()) == ["p1", "p3"]
    assert cat.set_index(["dataset", "parameter"]).loc[("p1", "k"), "value"] == 4.0
    summary = json.loads(run.summary_file.read_text())
    assert [d["ok"] for d in summary["datasets"]] == [True, False, True]
    assert "not a number" in summary["datasets"][1]["errors"][0]
    log = (tmp_path / "out/p2/batch.log").read_text()
    assert "stage read: failed" in log and "Traceback" in log
    assert "stage fit: done" in (tmp_path / "out/p1/batch.log").read_text()
    # fix the broken dataset: only its stages rerun, the catalogue gains it, one row per parameter
    (dss[1] / "data.txt").write_text("2.0")
    again = run_batch(dss, out=tmp_path / "out", executor=cluster, progress=False)
    assert again.ok
    st = _statuses(again)
    assert set(st["p1"].values()) == {"cached"} and set(st["p3"].values()) == {"cached"}
    assert st["p2"] == {"read": "done", "extra": "cached", "fit": "done"}
    cat = read_catalogue(again.catalogue)
    assert len(cat) == 6 and not cat.duplicated(["dataset", "pipeline", "parameter"]).any()
    with sqlite3.connect(again.catalogue) as con:
        assert len(pd.read_sql("SELECT * FROM parameters WHERE tissue = 'gelatin'", con)) == 4


def test_a_killed_worker_mid_batch_loses_nothing_and_the_rerun_completes_only_the_missing(fake, tmp_path):
    import dask
    import distributed  # noqa: F401  (its config must exist before dask.config.set changes it)

    dss = [fake(f"q{i}", float(i)) for i in range(3)]
    (dss[1] / "kill-me").write_text("")                     # its 'extra' stage kills its worker
    with dask.config.set({"distributed.scheduler.allowed-failures": 0}):
        ex = DaskExecutor(workers=2, dashboard=False)
        try:
            first = run_batch(dss, out=tmp_path / "out", executor=ex, progress=False)
        finally:
            ex.close()
    # with no retries allowed, the task on the killed worker fails (and possibly others that were
    # running there); every stage that finished is committed and the other datasets go on
    st = _statuses(first)
    assert st["q1"]["extra"] == "failed" and st["q1"]["fit"] == "skipped"
    assert "KilledWorker" in first.datasets[1].errors[0]
    finished = {(d, n) for d, s in st.items() for n, v in s.items() if v == "done"}
    assert len(finished) >= 3
    for d, n in finished:
        assert (tmp_path / "out" / d / "stages" / n / "stage.json").exists()
    in_cat = set(read_catalogue(first.catalogue).dataset.unique())
    assert in_cat == {d.name for d in first.datasets if d.ok} and "q1" not in in_cat
    with DaskExecutor(workers=2, dashboard=False) as ex2:
        second = run_batch(dss, out=tmp_path / "out", executor=ex2, progress=False)
    st2 = _statuses(second)
    assert second.ok
    cached = {(d, n) for d, s in st2.items() for n, v in s.items() if v == "cached"}
    done = {(d, n) for d, s in st2.items() for n, v in s.items() if v == "done"}
    # nothing finished is recomputed (a stage committed just before its worker died counts as finished too)
    assert cached >= finished and done == {(d, n) for d in st for n in st[d]} - cached
    assert ("q1", "extra") in done and ("q1", "fit") in done
    cat = read_catalogue(second.catalogue)
    assert len(cat) == 6 and cat.groupby("dataset").size().tolist() == [2, 2, 2]


def test_dataset_list_and_command_line_errors(fake, tmp_path, capsys):
    from needle_id.cli import main

    a, b = fake("r1", 1.0), fake("r2", 2.0)
    lst = tmp_path / "data" / "list.txt"
    lst.write_text("# two datasets\nr1\n\nr2   # second\n")
    assert read_dataset_list(lst) == [str(lst.parent / "r1"), str(lst.parent / "r2")]
    (tmp_path / "empty.txt").write_text("# nothing\n")
    with pytest.raises(NeedleIdError, match="empty"):
        read_dataset_list(tmp_path / "empty.txt")
    assert main(["batch", str(a), "--diagnose", "--workers", "1", "--quiet", "--out", str(tmp_path / "d")]) == 2
    out = capsys.readouterr().out
    assert "diagnosis of 'r1' failed: test" in out             # the flag reaches the report task
    assert "diagnosis of 'r1' failed" in (tmp_path / "d/r1/batch.log").read_text()
    assert main(["batch", "--out", str(tmp_path / "o")]) == 2
    assert "give DATASET folders or --list FILE" in capsys.readouterr().err
    code = main(["batch", "--list", str(lst), str(tmp_path / "missing"), "--workers", "1", "--quiet",
                 "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 2 and "2 of 3 dataset(s) fitted" in out and "cannot open dataset" in out
    assert main(["catalogue", "--catalogue", str(tmp_path / "o/catalogue.sqlite")]) == 0
    assert "4 row(s), 2 dataset(s)" in capsys.readouterr().out


def _pid_after(seconds: float) -> int:
    import time

    time.sleep(seconds)
    return os.getpid()


def _inner_work(n: int):
    def run(ctx):
        from needle_id.pipeline.batch import inner_executor

        with inner_executor() as pool:
            if pool == 1:
                return {"pids": [os.getpid()], "on_cluster": False}
            futs = [pool.submit(_pid_after, 0.3) for _ in range(n)]
            return {"pids": sorted({f.result() for f in futs}), "on_cluster": True}
    return run


def test_inner_parallel_work_goes_to_the_same_cluster_without_a_deadlock(cluster, tmp_path):
    from needle_id.pipeline import run_stages

    # two outer tasks fill both single-thread workers and wait for inner tasks: they must secede
    stages = [Stage("outer-a", _inner_work(6)), Stage("outer-b", _inner_work(6))]
    out = run_stages(stages, tmp_path / "run", executor=cluster)
    workers = set(cluster.client.run(os.getpid).values())
    for name in ("outer-a", "outer-b"):
        assert out[name].status == "done", out[name].message
        assert out[name].result["on_cluster"] and set(out[name].result["pids"]) <= workers
    assert set(out["outer-a"].result["pids"]) | set(out["outer-b"].result["pids"]) == workers
    # in process: one after the other, here
    seq = run_stages([Stage("outer", _inner_work(3))], tmp_path / "seq")
    assert seq["outer"].result == {"pids": [os.getpid()], "on_cluster": False}


def _tree(root: Path) -> dict:
    return {str(p): (p.stat().st_size, p.stat().st_mtime_ns) for p in sorted(root.rglob("*"))}


def test_real_recordings_in_a_batch_are_named_errors_and_left_untouched(tmp_path, capsys):
    """The real recordings (../shared/real) are not needle-id datasets (no manifest.toml; they
    are read by 'needle-id liver' and the tracking tests): a batch over them names each one
    and what is missing, fits the good dataset beside them, and modifies none of their files."""
    from _real import REAL

    from needle_id.cli import main

    folders = sorted(p for p in REAL.glob("*") if p.is_dir()) if REAL.is_dir() else []
    if not folders:
        pytest.skip(f"real recordings not found at {REAL} (see ../shared/real/README.md)")
    before = {str(f): _tree(f) for f in folders}
    code = main(["batch", *map(str, folders), "--workers", "1", "--quiet", "--out", str(tmp_path / "out")])
    out = capsys.readouterr().out
    assert code == 2 and f"0 of {len(folders)} dataset(s) fitted" in out
    summary = json.loads((tmp_path / "out" / "batch-summary.json").read_text())
    assert len(summary["datasets"]) == len(folders)
    for d, f in zip(summary["datasets"], folders):
        assert not d["ok"] and len(d["errors"]) == 1
        assert f"cannot open dataset {f}" in d["errors"][0] and "manifest.toml" in d["errors"][0]
    assert {str(f): _tree(f) for f in folders} == before          # raw data is never modified


@pytest.mark.slow
@pytest.mark.timeout(900)
def test_batch_with_diagnose_on_a_small_rig_dataset_sends_the_candidates_to_the_cluster(cluster, tmp_path):
    from distributed import get_task_stream
    from test_fit_pipeline import PIPE, TINY

    from needle_id.data.rig import synthesize_dataset

    # two repeats per insertion: the diagnosis compares gaps with the repeat spread
    (tmp_path / "tiny.toml").write_text(TINY.replace("repeats = 1", "repeats = 2"))
    (tmp_path / "pipe.toml").write_text(PIPE)
    ds = synthesize_dataset(tmp_path / "tiny.toml", tmp_path / "ds", seed=5)
    with get_task_stream(cluster.client) as ts:
        run = run_batch([ds], tmp_path / "pipe.toml", tmp_path / "out", executor=cluster, diagnose=True,
                        progress=False)
    (d,) = run.datasets
    assert d.ok, d.errors
    diag = json.loads((d.out_dir / "diagnosis" / "diagnosis.json").read_text())
    names = [c["name"] for c in diag["which"]["candidates"]]
    assert names[0] == "base" and len(names) >= 2
    # every candidate refit (base included) ran as its own task on the cluster
    n_inner = sum(str(t["key"]).startswith("fit_candidate") for t in ts.data)
    assert n_inner >= len(names)
    assert f"diagnosis {d.out_dir / 'diagnosis'}" in (d.out_dir / "batch.log").read_text()
