"""The architecture's layer rules (docs/design.md), checked on the source and on what importing loads."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
#: package folder -> top-level modules its files must never import
FORBIDDEN = {
    "saber_sim/models": {"highway_env", "gymnasium", "envs", "policies"},
    "envs": {"saber_sim"},
    "policies": {"saber_sim"},
}


def imported_roots(path: Path) -> set[str]:
    """Top-level module names a Python file imports (absolute imports, anywhere in the file)."""
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            roots.add(node.module.split(".")[0])
    return roots


@pytest.mark.parametrize("folder", sorted(FORBIDDEN))
def test_no_file_imports_a_forbidden_layer(folder):
    files = sorted((ROOT / folder).rglob("*.py"))
    assert files, f"no Python files under {folder}"
    bad = {str(f.relative_to(ROOT)): sorted(imported_roots(f) & FORBIDDEN[folder]) for f in files}
    assert not {f: m for f, m in bad.items() if m}


def test_imported_roots_sees_every_import_form(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("import a.b\nfrom c.d import e\nfrom . import f\ndef g():\n    import h\n")
    assert imported_roots(src) == {"a", "c", "h"}


def _loaded_after(code: str) -> set[str]:
    out = subprocess.run(
        [sys.executable, "-c", code + "; import sys; print(' '.join(sorted({m.split('.')[0] for m in sys.modules})))"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    return set(out.stdout.split())


def test_detectors_load_without_the_simulator():
    """Importing every detector (and so everything they import) never loads the simulator or scenarios."""
    loaded = _loaded_after(
        "from saber_sim.models import available, detector_class; [detector_class(n) for n in available()]"
    )
    assert "torch" in loaded  # the detectors really were imported
    assert not loaded & FORBIDDEN["saber_sim/models"]


def test_scenarios_and_behaviours_load_without_saber_sim():
    loaded = _loaded_after(
        "import envs, policies.anomalies, policies.ego, policies.extra_anomalies; import gymnasium as gym; "
        "gym.make('saber/DividedHighway-v0').reset(seed=0)"
    )
    assert "highway_env" in loaded
    assert "saber_sim" not in loaded


def test_saber_sim_refuses_a_foreign_envs_package(tmp_path):
    """Another distribution's top-level ``envs`` shadowing saber-sim's is an ImportError naming the fix."""
    (tmp_path / "envs").mkdir()
    (tmp_path / "envs" / "__init__.py").write_text("")
    res = subprocess.run(
        [sys.executable, "-c", "import saber_sim"],
        capture_output=True,
        text=True,
        cwd=tmp_path,
        env={"PYTHONPATH": str(tmp_path)},
    )
    assert res.returncode != 0
    assert "is not saber-sim's" in res.stderr and "virtual environment" in res.stderr
