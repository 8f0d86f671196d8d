"""Packaging: declared floors match what the code uses; an installed wheel finds its
default pipeline without a source checkout (issue 10)."""

from __future__ import annotations

import ast
import os
import re
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PKG = ROOT / "needle_id"


def _project() -> dict:
    return tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]


def _floor(spec: str) -> tuple[int, ...]:
    m = re.search(r">=\s*([0-9][0-9.]*)", spec)
    assert m, spec
    return tuple(int(x) for x in m.group(1).split("."))


def _sources() -> list[Path]:
    return sorted(PKG.rglob("*.py"))


def test_python_floor_covers_tomllib():
    """tomllib is standard from Python 3.11: either the floor is 3.11 or every import is guarded."""
    unguarded = []
    for p in _sources():
        tree = ast.parse(p.read_text())
        guarded = {id(n) for t in ast.walk(tree) if isinstance(t, ast.Try) for n in ast.walk(t)}
        for node in ast.walk(tree):
            if isinstance(node, ast.Import) and any(a.name == "tomllib" for a in node.names) \
                    and id(node) not in guarded:
                unguarded.append(p.relative_to(ROOT))
    if unguarded:
        assert _floor(_project()["requires-python"]) >= (3, 11), unguarded


def test_numpy_floor_covers_the_functions_used():
    """np.trapezoid exists from NumPy 2.0 (np.trapz before)."""
    users = [p.relative_to(ROOT) for p in _sources() if re.search(r"\bnp\.trapezoid\(", p.read_text())]
    numpy = next(d for d in _project()["dependencies"] if d.startswith("numpy"))
    if users:
        assert _floor(numpy) >= (2, 0), users


def test_installed_versions_meet_the_floors():
    from importlib.metadata import version

    assert sys.version_info[:2] >= _floor(_project()["requires-python"])[:2]
    for dep in _project()["dependencies"]:
        name = re.split(r"[\[<>=;\s]", dep, maxsplit=1)[0]      # without extras and markers
        have = tuple(int(x) for x in re.findall(r"\d+", version(name))[:2])
        assert have >= _floor(dep)[:2], (dep, have)


def test_packaged_default_pipeline_is_the_user_copy():
    from needle_id.pipeline.config import DEFAULT_PIPELINE, load_pipeline

    assert DEFAULT_PIPELINE.is_relative_to(PKG)
    assert DEFAULT_PIPELINE.read_bytes() == (ROOT / "pipelines" / "paper-protocol.toml").read_bytes()
    assert load_pipeline().name == "paper-protocol"


@pytest.mark.slow
def test_wheel_installs_and_runs_outside_the_source_tree(tmp_path):
    """Build a wheel from the project files, install it into a fresh venv and run the CLI
    from a folder outside the repository (the venv sees the system's dependencies)."""
    src = tmp_path / "src"
    src.mkdir()
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(ROOT / name, src / name)
    shutil.copytree(PKG, src / "needle_id", ignore=shutil.ignore_patterns("__pycache__"))
    build = subprocess.run([sys.executable, "-m", "pip", "wheel", str(src), "--no-deps", "-q",
                            "-w", str(tmp_path / "dist")], capture_output=True, text=True, timeout=300)
    if build.returncode != 0:
        pytest.skip(f"cannot build a wheel here (build backend from the package index?): "
                    f"{build.stderr.strip().splitlines()[-1] if build.stderr.strip() else build.returncode}")
    wheel = next((tmp_path / "dist").glob("needle_id-*.whl"))
    venv = tmp_path / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--system-site-packages", str(venv)], check=True, timeout=120)
    py = venv / "bin" / "python"
    subprocess.run([str(py), "-m", "pip", "install", "--no-deps", "--no-index", "-q", str(wheel)],
                   check=True, timeout=300)
    away = tmp_path / "elsewhere"
    away.mkdir()
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "NEEDLE_ID_LIVER_ROOT")}

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run([str(py), *args], cwd=away, capture_output=True, text=True, timeout=300, env=env)

    r = run("-c", "import needle_id, sys; from needle_id.pipeline.config import DEFAULT_PIPELINE, load_pipeline;"
                  "print(needle_id.__file__); print(DEFAULT_PIPELINE); print(load_pipeline().name)")
    assert r.returncode == 0, r.stderr
    mod, pipe, name = r.stdout.split()
    assert Path(mod).is_relative_to(venv) and Path(pipe).is_relative_to(venv) and name == "paper-protocol"
    cli = venv / "bin" / "needle-id"
    for args in (("fit", "--help"), ("liver", "--help"), ("presets",)):
        r = subprocess.run([str(cli), *args], cwd=away, capture_output=True, text=True, timeout=300, env=env)
        assert r.returncode == 0, (args, r.stderr)
    r = subprocess.run([str(cli), "fit", str(away / "missing")], cwd=away, capture_output=True, text=True,
                       timeout=300, env=env)
    assert r.returncode == 2 and "no such file or folder" in r.stderr
    r = subprocess.run([str(cli), "liver"], cwd=away, capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 2 and "no such folder" in r.stderr and "NEEDLE_ID_LIVER_ROOT" in r.stderr
    # real jobs on dataset paths, from outside the source tree (the simulator kernel would be compiled
    # anew for the venv's copy, minutes, so `fit` itself is exercised by tests/test_fit_pipeline.py)
    r = subprocess.run([str(cli), "dataset", "validate", str(ROOT / "datasets" / "demo-gelatin")], cwd=away,
                       capture_output=True, text=True, timeout=300, env=env)
    assert r.returncode == 0 and "0 error(s)" in r.stdout, r.stdout[-500:] + r.stderr[-500:]
    liver = ROOT.parent / "shared" / "real" / "liver-axial-force"
    if liver.is_dir():
        r = subprocess.run([str(cli), "liver", str(liver), "--out", str(away / "liver")], cwd=away,
                           capture_output=True, text=True, timeout=600, env=env)
        assert r.returncode == 0 and "39/39 trials analysed" in r.stdout, r.stdout[-500:] + r.stderr[-500:]
        assert (away / "liver").is_dir()


def _top_level_names(tree: ast.Module) -> set[str]:
    """Names a module binds at its top level (also inside top-level ``if``/``try`` blocks)."""
    names: set[str] = set()

    def visit(body):
        for node in body:
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, (ast.Import, ast.ImportFrom)):
                names.update((a.asname or a.name).split(".")[0] for a in node.names)
            elif isinstance(node, (ast.Assign, ast.AnnAssign)):
                for t in node.targets if isinstance(node, ast.Assign) else [node.target]:
                    names.update(n.id for n in ast.walk(t) if isinstance(n, ast.Name))
            elif isinstance(node, (ast.If, ast.Try)):
                visit(node.body)
                visit(getattr(node, "orelse", []))
                for h in getattr(node, "handlers", []):
                    visit(h.body)
    visit(tree.body)
    return names


@pytest.mark.parametrize("package", ["identify", "model"])
def test_every_module_declares_what_it_exports(package):
    """Explicit ``__all__`` in every module of identify and model, naming only what the module defines."""
    missing, unknown = [], []
    for path in sorted((PKG / package).rglob("*.py")):
        tree = ast.parse(path.read_text(), filename=str(path))
        decl = [n for n in tree.body if isinstance(n, (ast.Assign, ast.AnnAssign))
                and any(isinstance(t, ast.Name) and t.id == "__all__"
                        for t in (n.targets if isinstance(n, ast.Assign) else [n.target]))]
        rel = path.relative_to(PKG)
        if not decl:
            missing.append(str(rel))
            continue
        defined = _top_level_names(tree)
        lazy = "__getattr__" in defined                  # a lazy package resolves its names on access
        unknown += [f"{rel}: {n}" for n in ast.literal_eval(decl[0].value) if n not in defined and not lazy]
    assert not missing, missing
    assert not unknown, unknown
