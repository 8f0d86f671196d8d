"""The results catalogue: every identified parameter of every dataset in one SQLite file.

One row per (dataset, pipeline, parameter): value, stderr, 95 % interval, unit,
how it was obtained, identifiability, and provenance (package version, git
commit, hash of the dataset's input files, time).  Fit-quality figures that
Table I shows (cutting and deflection RMSE) are rows of ``kind = 'metric'``.

Writing a dataset's rows is one SQLite transaction that replaces the dataset's
previous rows (so a rerun leaves exactly one row per parameter), taken with
``BEGIN IMMEDIATE`` under a busy timeout: concurrent writers queue, none can
corrupt the file or see half a dataset.  Reading is one pandas call::

    pd.read_sql("SELECT * FROM parameters", sqlite3.connect("reports/catalogue.sqlite"))
"""

from __future__ import annotations

import math
import sqlite3
from contextlib import closing
from datetime import datetime, timezone
from pathlib import Path
from typing import TYPE_CHECKING, Any, Iterable, Mapping, Sequence

from ..errors import NeedleIdError

if TYPE_CHECKING:  # pandas is imported where it is used: importing the batch code stays cheap
    import pandas as pd

__all__ = ["COLUMNS", "catalogue_records", "create_catalogue", "write_records", "read_catalogue", "parse_where",
           "table1_entries"]

#: columns of the ``parameters`` table, in order
COLUMNS = ("dataset", "pipeline", "parameter", "kind", "value", "value_text", "stderr", "ci_low", "ci_high",
           "unit", "identifiable", "obtained", "note", "tissue", "dataset_path", "report_dir",
           "package_version", "git_commit", "input_hash", "created_utc")

_SCHEMA = """
CREATE TABLE IF NOT EXISTS parameters (
    dataset TEXT NOT NULL, pipeline TEXT NOT NULL, parameter TEXT NOT NULL, kind TEXT NOT NULL,
    value REAL, value_text TEXT, stderr REAL, ci_low REAL, ci_high REAL, unit TEXT, identifiable INTEGER,
    obtained TEXT, note TEXT, tissue TEXT, dataset_path TEXT, report_dir TEXT,
    package_version TEXT, git_commit TEXT, input_hash TEXT, created_utc TEXT,
    PRIMARY KEY (dataset, pipeline, parameter)
)"""

_METRICS = {"cutting_rmse_N": "N", "deflection_rmse_m": "m", "validation_rmse_m": "m"}


def _num(v: Any) -> float | None:
    if isinstance(v, bool) or not isinstance(v, (int, float)):
        return None
    return float(v) if math.isfinite(v) else None


def catalogue_records(dataset: str, pipeline: str, outcomes: Mapping[str, Any], *, tissue: str | None,
                      dataset_path: str, report_dir: str, input_hash: str,
                      package_version: str, git_commit: str | None) -> list[dict]:
    """Catalogue rows of one fitted dataset from its stage outcomes.

    Uses the report's own :func:`~needle_id.reports.fit_report.parameter_records`
    (the parameters of ``params.json``) and :func:`~needle_id.reports.fit_report.table1_entry`
    (the RMSE figures), so the catalogue and the report cannot disagree.
    """
    from ..reports.fit_report import parameter_records, table1_entry

    now = datetime.now(timezone.utc).isoformat(timespec="seconds")
    common = dict(dataset=dataset, pipeline=pipeline, tissue=tissue, dataset_path=dataset_path,
                  report_dir=report_dir, package_version=package_version, git_commit=git_commit,
                  input_hash=input_hash, created_utc=now)
    rows = []
    for r in parameter_records(outcomes):
        ci = r.get("ci95") or (None, None)
        v = r.get("value")
        rows.append(dict(common, parameter=r["parameter"], kind="parameter", value=_num(v),
                         value_text=None if _num(v) is not None or v is None else str(v),
                         stderr=_num(r.get("stderr")), ci_low=_num(ci[0]), ci_high=_num(ci[1]),
                         unit=r.get("unit"), identifiable=int(bool(r.get("identifiable", True))),
                         obtained=r.get("obtained"), note=r.get("note") or None))
    entry = table1_entry(dataset, outcomes)
    for k, unit in _METRICS.items():
        if _num(entry.get(k)) is not None:
            rows.append(dict(common, parameter=k, kind="metric", value=_num(entry[k]), value_text=None,
                             stderr=None, ci_low=None, ci_high=None, unit=unit, identifiable=1,
                             obtained="fit residual (see the dataset's report)", note=None))
    return rows


def _connect(path: Path) -> sqlite3.Connection:
    con = sqlite3.connect(str(path), timeout=60.0, isolation_level=None)
    con.execute("PRAGMA busy_timeout = 60000")
    return con


def _open(path: Path) -> sqlite3.Connection:
    """A connection to the catalogue at ``path``, its folder and table created if missing."""
    path.parent.mkdir(parents=True, exist_ok=True)
    con = _connect(path)
    con.execute("PRAGMA journal_mode = WAL")
    con.execute(_SCHEMA)
    return con


def create_catalogue(path: str | Path) -> Path:
    """Create the catalogue's (empty) table at ``path`` unless it exists; returns the path.

    A batch run calls this first, so its catalogue can be read even when no dataset
    of the run finished (an empty table, not a missing file).
    """
    path = Path(path)
    with closing(_open(path)):
        pass
    return path


def write_records(path: str | Path, rows: Sequence[Mapping[str, Any]],
                  replace: Iterable[tuple[str, str]] | None = None) -> int:
    """Store rows in the catalogue at ``path`` (created if missing) in one transaction.

    Parameters
    ----------
    path : path
        The SQLite file.
    rows : sequence of mapping
        Rows with the keys of :data:`COLUMNS` (missing keys are NULL).
    replace : iterable of (dataset, pipeline), optional
        Whose previous rows are deleted first; default: every (dataset, pipeline) in ``rows``.

    Returns the number of rows written.
    """
    path = Path(path)
    bad = [k for r in rows for k in r if k not in COLUMNS]
    if bad:
        raise NeedleIdError(f"{path}: unknown catalogue column(s) {sorted(set(bad))}")
    pairs = set(replace) if replace is not None else {(r["dataset"], r["pipeline"]) for r in rows}
    with closing(_open(path)) as con:
        con.execute("BEGIN IMMEDIATE")
        try:
            con.executemany("DELETE FROM parameters WHERE dataset = ? AND pipeline = ?", sorted(pairs))
            con.executemany(f"INSERT OR REPLACE INTO parameters ({', '.join(COLUMNS)}) "
                            f"VALUES ({', '.join('?' * len(COLUMNS))})",
                            [tuple(r.get(c) for c in COLUMNS) for r in rows])
            con.execute("COMMIT")
        except BaseException:
            con.execute("ROLLBACK")
            raise
    return len(rows)


def parse_where(items: Sequence[str] | None) -> dict[str, str]:
    """``["tissue=gelatin", ...]`` -> ``{"tissue": "gelatin"}`` (columns checked)."""
    out: dict[str, str] = {}
    for it in items or ():
        key, sep, val = it.partition("=")
        key = key.strip()
        if not sep or not key:
            raise NeedleIdError(f"--where expects key=value, got {it!r}")
        if key not in COLUMNS:
            raise NeedleIdError(f"--where: unknown catalogue column {key!r} (columns: {', '.join(COLUMNS)})")
        out[key] = val.strip()
    return out


def read_catalogue(path: str | Path, where: Mapping[str, str] | None = None) -> pd.DataFrame:
    """The catalogue as a DataFrame, rows matching every ``column = value`` of ``where``."""
    path = Path(path)
    if not path.is_file():
        raise NeedleIdError(f"{path}: no results catalogue here (run 'needle-id batch' first)")
    where = dict(where or {})
    for k in where:
        if k not in COLUMNS:
            raise NeedleIdError(f"unknown catalogue column {k!r}")
    sql = "SELECT * FROM parameters"
    if where:
        # numeric columns compare as numbers when the text is one
        sql += " WHERE " + " AND ".join(f"CAST({k} AS TEXT) = ?" if k not in ("value", "stderr")
                                        else f"{k} = ?" for k in where)
    sql += " ORDER BY dataset, pipeline, kind, parameter"
    import pandas as pd

    try:
        with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=60.0)) as con:
            return pd.read_sql(sql, con, params=list(where.values()))
    except (sqlite3.DatabaseError, pd.errors.DatabaseError) as exc:
        raise NeedleIdError(f"{path}: not a needle-id results catalogue ({exc})") from None


def table1_entries(df: pd.DataFrame) -> list[dict]:
    """Entries for :func:`needle_id.reports.table1` from catalogue rows, one per (dataset, pipeline)."""
    names = {"limiting_crack_speed_m_s": "V_l_m_s", "K_I0_Pa_sqrt_m": "K_I0_Pa_sqrt_m",
             "crack_exponent_m": "m", "youngs_modulus_Pa": "E_Pa", "stiffness_Ks_N_m2": "K_s_N_m2",
             "damping_Cs_Ns_m2": "C_s_Ns_m2", "cutting_rmse_N": "cutting_rmse_N",
             "deflection_rmse_m": "deflection_rmse_m"}
    import pandas as pd

    entries = []
    for (ds, _pipe), g in df.groupby(["dataset", "pipeline"], sort=True):
        e: dict[str, Any] = {"tissue": ds}
        for _, r in g.iterrows():
            out = names.get(r["parameter"])
            if out is None:
                continue
            if r["kind"] == "parameter" and not bool(r["identifiable"]):
                e[out] = "not identifiable"
            else:
                e[out] = None if pd.isna(r["value"]) else float(r["value"])
        entries.append(e)
    return entries
