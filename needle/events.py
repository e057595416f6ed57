"""Faults and events: every mode change and every fault is one of these, and each is logged."""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum


class Severity(str, Enum):
    INFO = "info"          # mode changes, operator actions
    WARNING = "warning"    # degraded but safe (an observation gated, a frame late)
    FAULT = "fault"        # needs a reaction: the supervisor stops motion


@dataclass(frozen=True)
class Event:
    """Something that happened. `source` is the module (e.g. "drivers.stage.needle"),
    `code` a stable machine-readable name (e.g. "HEARTBEAT_LOST"), `message` for people."""

    t: float
    source: str
    code: str
    message: str
    severity: Severity = Severity.INFO
    data: dict = field(default_factory=dict)


@dataclass(frozen=True)
class Fault(Event):
    """An event that demands a defined reaction; `reaction` records which one was taken."""

    severity: Severity = Severity.FAULT
    reaction: str = ""
