"""Package list for the folder -> `needle.*` mapping that pyproject.toml's `package-dir` declares (the
one place it is written). setuptools' automatic discovery cannot follow a package-dir mapping, so every
sub-package of each mapped folder is found here and named into the `needle` namespace. Folders
without an __init__.py are data (the shipped checkpoints, scenario suites, recipes, campaigns, tracker
settings): found as namespace packages so that a non-editable install carries their files too
(pyproject's package-data patterns); the kept candidate runs are for reproduction only and stay out."""
import tomllib
from pathlib import Path

from setuptools import find_namespace_packages, setup

ROOT = Path(__file__).resolve().parent
PACKAGE_DIR = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def _packages() -> list[str]:
    names = []
    for namespace, folder in PACKAGE_DIR.items():
        names.append(namespace)
        found = find_namespace_packages(where=str(ROOT / folder), exclude=["*__pycache__*", "checkpoints.candidates*"])
        names += [f"{namespace}.{sub}" for sub in found]
    return names


if __name__ == "__main__":      # setuptools runs this file as __main__; tests import _packages
    setup(packages=_packages())
