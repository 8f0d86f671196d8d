"""The results catalogue: one row per parameter per dataset, atomic concurrent writes, filters, Table I."""

from __future__ import annotations

import multiprocessing as mp
import sqlite3

import pandas as pd
import pytest

from needle_id.cli import main
from needle_id.errors import NeedleIdError
from needle_id.pipeline.catalogue import (catalogue_records, parse_where, read_catalogue, table1_entries,
                                          write_records)
from needle_id.params import tissue_preset
from needle_id.pipeline.runner import StageOutcome
from needle_id.pipeline.stage_results import CuttingResult, FinalFitResult, FrictionResult

pytestmark = pytest.mark.timeout(120)


def _outcomes(ks: float, vl_identifiable: bool = True) -> dict:
    lugre = dict(coulomb_N_m=1.0, static_N_m=1.2, stribeck_velocity_m_s=0.01, viscous_Ns_m2=5.0,
                 bristle_stiffness_N_m2=1e4, bristle_damping_Ns_m2=10.0)
    fr = FrictionResult.from_dict(dict(lugre=lugre, rmse_N=0.01, table=dict(
        parameters={k: dict(stderr=0.1 * v, identifiable=True) for k, v in lugre.items()})))
    cu = CuttingResult(best_fit={}, estimates=dict(
        limiting_crack_speed_m_s=dict(value=0.5, stderr=0.05, identifiable=vl_identifiable),
        K_I0_Pa_sqrt_m=dict(value=6000.0, stderr=100.0, identifiable=True),
        crack_exponent_m=dict(value=1.5, stderr=0.1, identifiable=True)),
        E_Pa=30e3, E_source="manifest", rmse_N=0.02)
    ff = FinalFitResult(values=dict(stiffness_Ks_N_m2=ks, damping_Cs_Ns_m2=500.0),
                        stderr=dict(stiffness_Ks_N_m2=0.02 * ks, damping_Cs_Ns_m2=20.0),
                        intervals=dict(stiffness_Ks_N_m2=[0.9 * ks, 1.1 * ks], damping_Cs_Ns_m2=None),
                        fit=dict(parameters=[], rmse_m=2e-4), calibration_conditions=["v10"],
                        tissue=tissue_preset("gelatin"), conditions=[])
    return {n: StageOutcome(n, "done", r, 1.0) for n, r in (("friction", fr), ("cutting", cu), ("final-fit", ff))}


def _rows(name: str, ks: float, tissue: str = "gelatin", **kw) -> list[dict]:
    return catalogue_records(name, "paper", _outcomes(ks, **kw), tissue=tissue, dataset_path=f"/data/{name}",
                             report_dir=f"/r/{name}", input_hash="abc", package_version="0.1.0",
                             git_commit="deadbeef")


def test_one_row_per_parameter_per_dataset_after_a_rerun(tmp_path):
    cat = tmp_path / "cat.sqlite"
    write_records(cat, _rows("p1", 4000.0))
    write_records(cat, _rows("p2", 5000.0))
    n1 = len(read_catalogue(cat))
    write_records(cat, _rows("p1", 4100.0))                  # rerun of p1 with a new result
    df = read_catalogue(cat)
    assert len(df) == n1
    assert not df.duplicated(["dataset", "pipeline", "parameter"]).any()
    ks = df[df.parameter == "stiffness_Ks_N_m2"].set_index("dataset")["value"]
    assert ks["p1"] == 4100.0 and ks["p2"] == 5000.0
    r = df[(df.dataset == "p1") & (df.parameter == "stiffness_Ks_N_m2")].iloc[0]
    assert (r.stderr, r.ci_low, r.ci_high, r.unit) == (82.0, pytest.approx(3690.0), pytest.approx(4510.0), "N/m^2")
    assert r.git_commit == "deadbeef" and r.input_hash == "abc" and r.created_utc
    assert "simulator" in r.obtained
    # one pandas call reads it
    with sqlite3.connect(cat) as con:
        assert len(pd.read_sql("SELECT * FROM parameters", con)) == n1


def _writer(args):
    path, i = args
    for rep in range(5):
        write_records(path, _rows(f"d{i}", 1000.0 + 10 * i + rep))
    return i


def test_concurrent_writers_do_not_corrupt_it(tmp_path):
    cat = tmp_path / "cat.sqlite"
    with mp.get_context("spawn").Pool(4) as pool:
        assert sorted(pool.map(_writer, [(str(cat), i) for i in range(8)])) == list(range(8))
    with sqlite3.connect(cat) as con:
        assert con.execute("PRAGMA integrity_check").fetchone()[0] == "ok"
    df = read_catalogue(cat)
    per = df.groupby("dataset").size()
    assert len(per) == 8 and per.nunique() == 1             # every dataset complete, none half-written
    ks = df[df.parameter == "stiffness_Ks_N_m2"].set_index("dataset")["value"]
    assert all(ks[f"d{i}"] == 1000.0 + 10 * i + 4 for i in range(8))   # the last write of each wins


def test_filters_and_table1_from_the_catalogue(tmp_path, capsys):
    cat = tmp_path / "cat.sqlite"
    write_records(cat, _rows("gel-1", 4000.0))
    write_records(cat, _rows("gel-2", 4400.0, vl_identifiable=False))
    write_records(cat, _rows("liver-1", 9000.0, tissue="liver"))
    gel = read_catalogue(cat, parse_where(["tissue=gelatin"]))
    assert set(gel.dataset) == {"gel-1", "gel-2"}
    entries = {e["tissue"]: e for e in table1_entries(gel)}
    assert entries["gel-1"]["K_s_N_m2"] == 4000.0 and entries["gel-1"]["deflection_rmse_m"] == 2e-4
    assert entries["gel-2"]["V_l_m_s"] == "not identifiable"
    assert main(["report", "table1", "--catalogue", str(cat), "--where", "tissue=gelatin",
                 "--out", str(tmp_path / "t1")]) == 0
    t1 = pd.read_csv(tmp_path / "t1/table1.csv")
    assert list(t1["tissue"]) == ["gel-1", "gel-2"] and list(t1["K_s [N/m^2]"]) == [4000.0, 4400.0]
    assert t1["E [kPa]"].tolist() == [30.0, 30.0]
    assert main(["catalogue", "--catalogue", str(cat), "--where", "parameter=stiffness_Ks_N_m2"]) == 0
    out = capsys.readouterr().out
    assert "liver-1" in out and "3 row(s), 3 dataset(s)" in out


def test_bad_queries_are_clear_errors(tmp_path, capsys):
    cat = tmp_path / "cat.sqlite"
    with pytest.raises(NeedleIdError, match="no results catalogue"):
        read_catalogue(cat)
    write_records(cat, _rows("a", 1.0))
    with pytest.raises(NeedleIdError, match="unknown catalogue column 'colour'"):
        parse_where(["colour=red"])
    with pytest.raises(NeedleIdError, match="key=value"):
        parse_where(["tissue"])
    assert main(["report", "table1", "--catalogue", str(cat), "--where", "tissue=steel",
                 "--out", str(tmp_path / "t")]) == 2
    assert "no catalogue rows match tissue=steel" in capsys.readouterr().err
    (tmp_path / "junk.sqlite").write_text("not a database at all" * 100)
    assert main(["catalogue", "--catalogue", str(tmp_path / "junk.sqlite")]) == 2
