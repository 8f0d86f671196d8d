"""``needle-id batch`` on a LocalCluster on loopback with 2 workers.

The orchestration is tested on small fake datasets whose stages are tiny
functions (the real stages cost minutes; the real chain through the executor is
covered by tests/test_fit_pipeline.py, whose 'needle-id fit' runs on a LocalCluster).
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
