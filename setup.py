"""Package list for the folder -> `needle.*` mapping declared in pyproject.toml.

setuptools' automatic discovery cannot follow a package-dir mapping, so every sub-package of
each card folder is found here and renamed into the `needle` namespace.
"""
from setuptools import find_packages, setup

FOLDERS = {"needle": "needle", "perception": "needle.perception", "control": "needle.control",
           "drivers": "needle.drivers", "scenarios": "needle.scenarios"}


def _packages() -> list[str]:
    names = []
    for folder, namespace in FOLDERS.items():
        names.append(namespace)
        names += [f"{namespace}.{sub}" for sub in find_packages(where=folder)]
    return names


setup(packages=_packages())
