"""Dataset-level runners and their CLI (issue 4, "Interface and outputs" and "Bad input").

One small virtual-rig dataset (module fixture, ~7 s to synthesise) is identified once by
``run_friction``, ``run_cutting`` and ``run_relaxation``; the tests check the output folders,
the accuracy against the dataset's ``truth.toml``, the CLI and the bad-input messages.

Protocol and tolerances (the small protocol, checked on seeds 1..6 of this truth):

- friction: one 90 s sweep 0.05..0.2 Hz, amplitude 10 mm about 40 mm (|v| <= 12.6 mm/s).
  Compared with the friction trial's own truth (``generated.trials``).  Seeds 1..6 gave
  Coulomb within 0.8 %, viscous within 5 %, static -5..-6 % (a small systematic low bias of
  the Stribeck peak).  Tolerances: Coulomb 5 %, viscous 10 %, static 10 %.
  (An 8 mm amplitude at the same depth made the steady fit stop at viscous = 0, see the report.)
- cutting: 8 velocities 5..40 mm/s, 2 trials each, 30 mm deep.  The per-trial K_I0 scatter
  is set to 0.5 % (default 2 %): with 16 trials and 2 % scatter the V_l standard error is
  10..45 % and V_l came out 17..60 % off on several seeds, so 10 % on V_l is not something
  that protocol allows.  With 0.5 % scatter seeds 1..6 gave K_I0 within 1.2 %, V_l within 8 %
  (stderr 3..6 %), m within 6 %.  Tolerances: K_I0 5 % (at the manifest E, set to the truth
  E), V_l 10 %, m 10 %, and the truth V_l inside the reported 95 % interval.
- relaxation: one 5 mm flat-punch indentation held 20 s (truth E(t) = E (1 + sum g_i
  exp(-t/tau_i)), tau up to 30 s).  One SLS arm stays near E(t_hold) (+18 %); the runner's
  BIC-chosen Prony fit (3 arms here) must give E within 2.5 of its standard errors (wide
  here: the hold is shorter than the slowest relaxation); the truth K_s and C_s must lie
  inside the bounds of the start file.
"""

from __future__ import annotations

import hashlib
import json
import math
import re
import shutil
from pathlib import Path

import pytest
import tomllib

import needle_id
from needle_id.cli import main
from needle_id.data import open_dataset
from needle_id.data.rig import synthesize_dataset
from needle_id.errors import StageError
from needle_id.identify import run_cutting, run_friction, run_relaxation
from needle_id.identify.runners import relaxation_long_time_modulus, relaxation_modulus_rel_sd

SEED = 4
PROTOCOL = """
[tissue]
preset = "gelatin"
K_I0_Pa_sqrt_m = 6000.0
[scatter]
K_I0_rel = 0.005
[protocol]
pre_s = 0.8
post_s = 0.3
calibration = false
insertions = []
[protocol.friction]
trials = {fr_trials}
duration_s = 90.0
amplitude_mm = 10.0
mean_depth_mm = 40.0
[protocol.cutting]
velocities_mm_s = {velocities}
trials = 2
depth_mm = {depth}
[protocol.relaxation]
depths_mm = {relax}
hold_s = 20.0
"""
VELOCITIES = [5.0, 10.0, 15.0, 20.0, 25.0, 30.0, 35.0, 40.0]


def _make(base: Path, name: str, *, fr_trials: int = 1, velocities=VELOCITIES, depth: float = 30.0,
          relax=(5.0,), manifest_E: bool = True) -> Path:
    truth = base / f"{name}.toml"
    truth.write_text(f'name = "{name}"\n' + PROTOCOL.format(
        fr_trials=fr_trials, velocities=list(velocities), depth=depth, relax=list(relax)))
    root = synthesize_dataset(truth, base / name, seed=SEED)
    if manifest_E:
        # the rig writes no phantom E (a real lab would measure it separately): use the truth's
        E = tomllib.loads((root / "truth.toml").read_text())["tissue"]["youngs_modulus_Pa"]
        man = root / "manifest.toml"
        text = man.read_text()
        assert "youngs_modulus_Pa" not in text.split("[needle]")[0]
        man.write_text(text.replace("[phantom]\n", f"[phantom]\nyoungs_modulus_Pa = {E!r}\n", 1))
    return root


def _snapshot(root: Path) -> dict[str, tuple[str, int]]:
    return {str(p.relative_to(root)): (hashlib.sha256(p.read_bytes()).hexdigest(), p.stat().st_mtime_ns)
            for p in sorted(root.rglob("*")) if p.is_file()}


def _truth(root: Path) -> dict:
    return tomllib.loads((root / "truth.toml").read_text())


def _drop_kind(src: Path, dst: Path, kind: str) -> Path:
    """Copy of a dataset without the experiments of one kind (manifest entries and files)."""
    shutil.copytree(src, dst)
    man = dst / "manifest.toml"
    head, *blocks = man.read_text().split("\n[[experiments]]\n")
    keep = [b for b in blocks if f'kind = "{kind}"' not in b]
    assert len(keep) < len(blocks)
    man.write_text("\n[[experiments]]\n".join([head, *keep]))
    shutil.rmtree(dst / kind)
    return dst


@pytest.fixture(scope="module")
def rig(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """The dataset, each runner's output folder and result, and the dataset before / after."""
    base = tmp_path_factory.mktemp("runners")
    root = _make(base, "runners-gelatin")
    before = _snapshot(root)
    ds = open_dataset(root)
    out = base / "out"
    fr = run_friction(ds, out / "friction")
    cut = run_cutting(ds, out / "cutting", friction=fr)
    rel = run_relaxation(ds, out / "relaxation")
    return {"base": base, "root": root, "before": before, "after": _snapshot(root), "out": out,
            "friction": fr, "cutting": cut, "relaxation": rel}


# ---- interface and outputs -------------------------------------------------------------

def test_raw_folder_untouched(rig: dict) -> None:
    assert rig["after"] == rig["before"]             # same files, same hashes, same mtimes
    for stage in ("friction", "cutting", "relaxation"):
        assert rig["root"] not in (rig["out"] / stage).resolve().parents


@pytest.mark.parametrize("stage, kind, plots, extra", [
    ("friction", "friction", ["friction_velocity_map.png"], []),
    ("cutting", "cutting", ["cutting_force_vs_velocity.png"], ["cutting_force_per_velocity.csv"]),
    ("relaxation", "relaxation", ["relaxation_relax-d05.png"], ["tissue_start.toml"]),
])
def test_output_folder(rig: dict, stage: str, kind: str, plots: list[str], extra: list[str]) -> None:
    out = rig["out"] / stage
    names = {p.name for p in out.iterdir()}
    assert names == {"parameters.json", "report.md", *plots, *extra}
    for png in plots:
        data = (out / png).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, png
    par = json.loads((out / "parameters.json").read_text())
    assert par["stage"] == stage and par["dataset"] == "runners-gelatin"
    # values, uncertainties and units of every fitted parameter
    tables = ([f for f in par["fits"].values()] if stage == "friction" else
              [par["fit"]] if stage == "cutting" else
              [t for f in par["fits"].values() for t in (f["kelvin_voigt"], f["sls"])])
    assert tables
    for tab in tables:
        for name, p in tab["parameters"].items():
            assert p["unit"], name
            assert p["value"] is not None and math.isfinite(p["value"]), name
            if p["vary"]:
                assert "stderr" in p and (p["stderr"] is None or p["stderr"] >= 0), name
        assert any(p["stderr"] for p in tab["parameters"].values())
    # provenance: version and the hashes of exactly this stage's input files
    prov = par["provenance"]
    assert prov["package_version"] == needle_id.__version__
    ds = open_dataset(rig["root"])
    keys = ("force",) if kind == "relaxation" else ("ft", "robot")
    expected = {str(e.file(k)) for e in ds.experiments(kind=kind) for k in keys}
    assert set(prov["inputs"]) == expected
    for path, digest in prov["inputs"].items():
        assert digest == hashlib.sha256(Path(path).read_bytes()).hexdigest(), path
    report = (out / "report.md").read_text()
    assert report.startswith("# ") and "runners-gelatin" in report
    for png in plots:
        assert f"({png})" in report


def test_cutting_outputs_record_E_and_velocities(rig: dict) -> None:
    par = json.loads((rig["out"] / "cutting" / "parameters.json").read_text())
    assert par["youngs_modulus_source"] == "manifest"
    assert par["youngs_modulus_Pa"] == _truth(rig["root"])["tissue"]["youngs_modulus_Pa"]
    measured = [1e3 * v for v in par["per_velocity"]["velocity_m_s"]]    # plateau velocities
    assert measured == pytest.approx(VELOCITIES, rel=1e-3)
    assert par["per_velocity"]["n_trials"] == [2] * len(VELOCITIES)
    assert len(par["trials"]) == 2 * len(VELOCITIES)


def test_relaxation_start_file(rig: dict) -> None:
    start = tomllib.loads((rig["out"] / "relaxation" / "tissue_start.toml").read_text())
    tissue = _truth(rig["root"])["tissue"]
    for key, true in (("K_s_N_m2", tissue["stiffness_Ks_N_m2"]), ("C_s_Ns_m2", tissue["damping_Cs_Ns_m2"])):
        s = start[key]
        assert s["unit"] and s["min"] < s["value"] < s["max"], key
        assert s["min"] < true < s["max"], key
    assert set(start["provenance"]["inputs"]) == {str(rig["root"] / "relaxation" / "relax-d05.csv.gz")}


# ---- accuracy against truth.toml ---------------------------------------------------------

def test_friction_accuracy(rig: dict) -> None:
    true = next(t for t in _truth(rig["root"])["generated"]["trials"] if t["kind"] == "friction")
    p = rig["friction"].lugre_params()
    assert p.coulomb_N_m == pytest.approx(true["coulomb_N_m"], rel=0.05)
    assert p.viscous_Ns_m2 == pytest.approx(true["viscous_Ns_m2"], rel=0.10)
    assert p.static_N_m == pytest.approx(true["static_N_m"], rel=0.10)
    assert p.static_N_m > p.coulomb_N_m


def test_cutting_accuracy(rig: dict) -> None:
    tissue = _truth(rig["root"])["tissue"]
    fit = rig["cutting"]
    assert all(p.identifiable for p in fit.parameters)
    assert fit.value("K_I0_Pa_sqrt_m") == pytest.approx(tissue["K_I0_Pa_sqrt_m"], rel=0.05)
    assert fit.value("limiting_crack_speed_m_s") == pytest.approx(tissue["limiting_crack_speed_m_s"], rel=0.10)
    assert fit.value("crack_exponent_m") == pytest.approx(tissue["crack_exponent_m"], rel=0.10)
    lo, hi = fit["limiting_crack_speed_m_s"].ci95
    assert lo < tissue["limiting_crack_speed_m_s"] < hi


def test_relaxation_long_time_modulus(rig: dict) -> None:
    truth = _truth(rig["root"])
    E, nu = truth["tissue"]["youngs_modulus_Pa"], truth["tissue"]["poisson_ratio"]
    rel = truth["relaxation"]
    t_hold = 20.0
    E_hold = E * (1 + sum(g * math.exp(-t_hold / tau) for g, tau in zip(rel["prony_ratios"], rel["prony_tau_s"])))
    (fit,) = rig["relaxation"]
    k = next(p for p in fit.sls.parameters if p.name == "k_inf_N_m")
    conv = (1 - nu**2) / (2 * 0.5e-3 * rel["indenter_diameter_mm"])      # Sneddon flat punch
    E_inf, se = k.value * conv, k.stderr * conv
    # the runner chooses the Prony order (BIC): a single arm would sit near E(t_hold), far above
    # E; with 3 arms the 20 s hold extrapolates to E within its (here wide) standard error
    assert fit.sls.model != "standard linear solid"
    assert abs(E_inf - E) < 2.5 * se
    assert E_hold > 1.1 * E                            # what one arm would have been near
    ds = open_dataset(rig["root"])
    assert relaxation_long_time_modulus(ds, [fit]) == pytest.approx(E_inf)
    assert relaxation_modulus_rel_sd(ds, [fit]) == pytest.approx(se / E_inf)
    assert fit.sls.rmse < fit.rmse                     # SLS fits a relaxing record better than KV


# ---- command line ----------------------------------------------------------------------

def test_cli_commands_print_values(rig: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture) -> None:
    monkeypatch.chdir(tmp_path)                        # default outputs would go to ./reports
    root = str(rig["root"])
    assert main(["friction", root, "--out", str(tmp_path / "fr")]) == 0
    text = capsys.readouterr().out
    p = rig["friction"].lugre_params()
    assert f"Coulomb {p.coulomb_N_m:.4g} N/m" in text and f"viscous {p.viscous_Ns_m2:.4g}" in text
    assert main(["cutting", root, "--out", str(tmp_path / "cut"),
                 "--friction", str(tmp_path / "fr" / "parameters.json")]) == 0
    text = capsys.readouterr().out
    for name in ("K_I0_Pa_sqrt_m", "limiting_crack_speed_m_s", "crack_exponent_m"):
        assert f"{name} = {rig['cutting'].value(name):.4g}" in text, text
    assert main(["relaxation", root, "--out", str(tmp_path / "rel")]) == 0
    text = capsys.readouterr().out
    assert "1 experiment(s) fitted" in text and "tissue_start.toml" in text
    assert (tmp_path / "rel" / "tissue_start.toml").is_file()
    assert not (tmp_path / "reports").exists()
    assert _snapshot(rig["root"]) == rig["before"]


# ---- bad input -------------------------------------------------------------------------

def _cli_error(argv: list[str], capsys: pytest.CaptureFixture) -> str:
    assert main(argv) == 2
    cap = capsys.readouterr()
    lines = cap.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("needle-id: error: "), cap.err
    assert "Traceback" not in cap.err
    return lines[0]


def test_missing_friction_experiment(rig: dict, tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                     capsys: pytest.CaptureFixture) -> None:
    root = _drop_kind(rig["root"], tmp_path / "no-friction", "friction")
    ds = open_dataset(root)
    with pytest.raises(StageError, match=r"friction identification: .*no 'friction' experiment"):
        run_friction(ds, tmp_path / "out" / "friction")
    assert not (tmp_path / "out" / "friction").exists()
    # the other pipelines still run on the same dataset
    cut = run_cutting(ds, tmp_path / "out" / "cutting")          # zero-length intercept, no friction
    assert cut.value("K_I0_Pa_sqrt_m") == pytest.approx(6000.0, rel=0.05)
    assert (tmp_path / "out" / "cutting" / "parameters.json").is_file()
    assert len(run_relaxation(ds, tmp_path / "out" / "relaxation")) == 1
    assert (tmp_path / "out" / "relaxation" / "tissue_start.toml").is_file()
    monkeypatch.chdir(tmp_path)
    msg = _cli_error(["friction", str(root), "--out", str(tmp_path / "cli-fr")], capsys)
    assert "no 'friction' experiment" in msg
    assert main(["cutting", str(root), "--out", str(tmp_path / "cli-cut")]) == 0
    assert "no friction experiment" in capsys.readouterr().out
    assert not (tmp_path / "reports").exists()


def test_cutting_trial_too_short(rig: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = _make(tmp_path, "short-cut", fr_trials=0, velocities=[10.0, 20.0], depth=3.0, relax=())
    with pytest.raises(StageError, match=r"cutting identification: .*(too short|no steady window)") as exc:
        run_cutting(open_dataset(root), tmp_path / "out")
    assert "short-cut" in str(exc.value)
    assert not (tmp_path / "out").exists()
    msg = _cli_error(["cutting", str(root), "--out", str(tmp_path / "out")], capsys)
    assert re.search("too short|no steady window", msg)


def test_single_velocity(rig: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    root = _make(tmp_path, "one-velocity", fr_trials=0, velocities=[20.0], relax=())
    with pytest.raises(StageError, match=r"single velocity \(20 mm/s\): V_l and m are not identifiable"):
        run_cutting(open_dataset(root), tmp_path / "out")
    assert not (tmp_path / "out").exists()
    msg = _cli_error(["cutting", str(root), "--out", str(tmp_path / "out")], capsys)
    assert "single velocity" in msg and "not identifiable" in msg


def test_no_youngs_modulus(rig: dict, tmp_path: Path, capsys: pytest.CaptureFixture) -> None:
    """The rig manifest has no phantom E: an error naming it, or E given (e.g. from relaxation)."""
    root = _make(tmp_path, "no-E", fr_trials=0, velocities=[10.0, 30.0], relax=(), manifest_E=False)
    ds = open_dataset(root)
    with pytest.raises(StageError, match="youngs_modulus_Pa"):
        run_cutting(ds, tmp_path / "out")
    run_cutting(ds, tmp_path / "out", youngs_modulus_Pa=59900.0)
    par = json.loads((tmp_path / "out" / "parameters.json").read_text())
    assert par["youngs_modulus_source"] == "relaxation fits" and par["youngs_modulus_Pa"] == 59900.0
    assert "youngs_modulus_Pa" in _cli_error(["cutting", str(root), "--out", str(tmp_path / "o2")], capsys)
