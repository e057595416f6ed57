"""One import namespace: the card's folders are installed as `needle.perception`, `needle.control`,
`needle.drivers` and `needle.scenarios` (pyproject's package-dir). A bare `import control` from the
repository root would load ./control (and shadow python-control); a bare `import perception.x` beside
`needle.perception.x` would load the same file as two modules with two copies of every class."""
import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
FOLDERS = ("perception", "control", "drivers", "scenarios")
CODE = [ROOT / name for name in ("needle", *FOLDERS, "tests")]


def _bare_imports(path: Path, root: Path = ROOT) -> list[str]:
    found = []
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            names = [alias.name for alias in node.names]
        elif isinstance(node, ast.ImportFrom) and node.level == 0 and node.module:
            names = [node.module]
        else:
            continue
        found += [f"{path.relative_to(root)}:{node.lineno}: {name}" for name in names
                  if name.split(".")[0] in FOLDERS]
    return found


def test_no_bare_imports_of_the_card_folders():
    files = [path for folder in CODE for path in folder.rglob("*.py")]
    assert len(files) > 100
    bare = [line for path in files for line in _bare_imports(path)]
    assert not bare, "import these through the needle namespace:\n" + "\n".join(bare)


def test_the_scan_finds_a_bare_import(tmp_path):
    sample = tmp_path / "sample.py"
    sample.write_text("import os\nfrom control.kinematics import NeedleModel\nimport drivers.can as c\n")
    assert [line.split(": ")[1] for line in _bare_imports(sample, tmp_path)] == ["control.kinematics", "drivers.can"]


def test_the_mapping_is_written_once():
    assert "package-dir" in (ROOT / "pyproject.toml").read_text()
    setup_py = (ROOT / "setup.py").read_text()
    assert "needle.perception" not in setup_py and "package-dir" in setup_py


def test_importing_the_package_loads_no_bare_folder_module():
    """From the repository root (where ./control would shadow python-control), the CLI and the loop's
    modules import only through `needle`."""
    code = ("import sys, needle.cli, needle.scenarios.run.runner, needle.perception.tracker; "
            f"print(sorted(m for m in sys.modules if m.split('.')[0] in {FOLDERS!r}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "[]", out.stdout


def test_a_non_editable_install_carries_the_data_folders():
    """`pip install .` (not only the editable `make setup`) must carry the shipped checkpoints, the
    scenario suites and the recipes: they sit in folders without an __init__.py."""
    import importlib.util

    spec = importlib.util.spec_from_file_location("needle_setup", ROOT / "setup.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)          # not __main__: defines _packages, runs no setup()
    packages = set(module._packages())
    for data in ("needle.perception.checkpoints", "needle.scenarios.suites", "needle.perception.training.experiments",
                 "needle.perception.training.campaigns", "needle.perception.evaluation.settings"):
        assert data in packages
    assert not [p for p in packages if "candidates" in p or "__pycache__" in p]
