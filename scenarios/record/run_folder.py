"""Run folders: named from what a file says, each claimed by exactly one run before anything is written.

A name from a scenario or suite file becomes one path component: anything but letters, digits, `.`,
`_` and `-` turns into `_`, and no leading dot is left (so `../x` or `/etc` stays inside `runs/`). A
default folder is `<name>-<YYYYmmdd-HHMMSS>-<4 hex digits>`, made with an exclusive mkdir (a taken
name draws another suffix), so runs started in the same second never share one. Inside a folder the
run claims `scenario.json` with an exclusive create (the recorder does that first): of two runs
given the same `--out`, the second is refused before it writes anything.
"""
from __future__ import annotations

import os
import re
import secrets
import time
from pathlib import Path
from typing import TextIO

from needle.errors import UserError

UNSAFE = re.compile(r"[^A-Za-z0-9._-]+")
MAX_NAME = 96
ATTEMPTS = 32


def folder_name(name: str) -> str:
    """`name` as one safe path component (never empty, '.', '..' or hidden)."""
    safe = UNSAFE.sub("_", name).lstrip(".")[:MAX_NAME]
    return safe or "run"


def new_run_folder(parent: Path, name: str) -> Path:
    """A fresh folder `parent/<name>-<time>-<suffix>`, created (and so claimed) by this call."""
    stem = f"{folder_name(name)}-{time.strftime('%Y%m%d-%H%M%S')}"
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise UserError(f"{parent}: cannot create the runs folder ({exc.strerror})") from None
    for _ in range(ATTEMPTS):
        path = parent / f"{stem}-{secrets.token_hex(2)}"
        try:
            os.mkdir(path)
        except FileExistsError:
            continue
        except OSError as exc:
            raise UserError(f"{path}: cannot create the run folder ({exc.strerror})") from None
        return path
    raise UserError(f"{parent}: no free run folder name {stem}-XXXX after {ATTEMPTS} tries; pass --out DIR")


def claim(path: Path) -> TextIO:
    """Create `path` exclusively and return it open for writing; a second claimant gets a UserError."""
    try:
        return open(path, "x", encoding="utf-8")
    except FileExistsError:
        raise UserError(f"{path.parent}: another run already uses this folder ({path.name} exists); results are "
                        "never overwritten: choose a new folder") from None
