"""Package list for the folder -> `needle.*` mapping that pyproject.toml's `package-dir` declares (the
one place it is written). setuptools' automatic discovery cannot follow a package-dir mapping, so every
sub-package of each mapped folder is found here and named into the `needle` namespace."""
import tomllib
from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).resolve().parent
PACKAGE_DIR = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["package-dir"]


def _packages() -> list[str]:
    names = []
    for namespace, folder in PACKAGE_DIR.items():
        names.append(namespace)
        names += [f"{namespace}.{sub}" for sub in find_packages(where=str(ROOT / folder))]
    return names


setup(packages=_packages())
