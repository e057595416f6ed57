"""Which medium and case each sequence of an evaluation belongs to, and a one-line account of what
meta.json did not say, so that a dataset written by someone else is never grouped wrongly in silence.

The keys and their accepted spellings are GROUP_KEYS in the dataset module (docs/datasets.md).
A sequence without a usable label is counted under "all" along that dimension.
"""
from __future__ import annotations

from collections import Counter
from dataclasses import dataclass

from needle.perception.datasets.got10k import RESERVED_META, GROUP_KEYS, Sequence

UNGROUPED = "all"
_SHOWN_KEYS = 8      # at most this many of the keys found are named in the note


@dataclass(frozen=True)
class DimensionReport:
    """How one grouping dimension ('medium' or 'case') was read over the sequences."""

    dimension: str
    keys_used: dict[str, int]          # meta.json key -> number of sequences read from it
    missing: tuple[str, ...]           # sequences without a usable label (counted under "all")
    problems: tuple[str, ...]          # why present keys were unusable (distinct texts)
    found_keys: tuple[str, ...]        # meta.json keys seen on the sequences that lack a label
    without_meta: int = 0              # of the missing: sequences with no (or an empty) meta.json
    without_key: int = 0               # of the missing: a meta.json without any accepted key

    @property
    def clean(self) -> bool:
        """Every sequence has the label under its canonical key."""
        return not self.missing and set(self.keys_used) <= {self.dimension}

    def describe(self, sequences: int) -> str:
        parts = []
        other = {k: n for k, n in self.keys_used.items() if k != self.dimension}
        if other:
            parts.append("read from " + ", ".join(f"'{k}' ({n} sequence{'s' * (n != 1)})" for k, n in other.items()))
        if self.missing:
            reasons = list(self.problems)
            if self.without_key:
                found = list(self.found_keys[:_SHOWN_KEYS]) + (["..."] if len(self.found_keys) > _SHOWN_KEYS else [])
                reasons.append(f"meta.json has no '{self.dimension}' key (accepted: "
                               f"{', '.join(GROUP_KEYS[self.dimension])}; found: {', '.join(found) or 'none'})")
            if self.without_meta:
                reasons.append(f"{self.without_meta} without meta.json")
            parts.append(f"{len(self.missing)} of {sequences} sequences ungrouped, counted under "
                         f"'{UNGROUPED}': {'; '.join(reasons)}")
        return f"{self.dimension} " + "; ".join(parts)

    def to_json(self) -> dict:
        return {"keys_used": dict(self.keys_used), "accepted_keys": list(GROUP_KEYS[self.dimension]),
                "ungrouped_sequences": list(self.missing), "problems": list(self.problems),
                "keys_found_where_missing": list(self.found_keys), "without_meta_json": self.without_meta}


@dataclass(frozen=True)
class Grouping:
    """Per sequence name: (medium, case); plus how each dimension was read."""

    labels: dict[str, tuple[str, str]]
    dimensions: tuple[DimensionReport, ...]

    def of(self, sequence: str) -> tuple[str, str]:
        return self.labels[sequence]

    def note(self) -> str | None:
        """One line naming every dimension that was not read from its canonical key in every sequence;
        None when all were."""
        unclean = [d.describe(len(self.labels)) for d in self.dimensions if not d.clean]
        return ("grouping: " + " | ".join(unclean)) if unclean else None

    def to_json(self) -> dict:
        return {"note": self.note(), **{d.dimension: d.to_json() for d in self.dimensions}}


def resolve_groups(sequences: list[Sequence]) -> Grouping:
    values: dict[str, dict[str, str]] = {s.name: {} for s in sequences}
    reports = []
    for dimension in GROUP_KEYS:
        used: Counter[str] = Counter()
        missing, problems, found, without_meta, without_key = [], [], set(), 0, 0
        for sequence in sequences:
            label = sequence.group(dimension)
            if label.value is None:
                missing.append(sequence.name)
                if label.problem and label.problem not in problems:
                    problems.append(label.problem)
                without_meta += not sequence.meta
                without_key += bool(sequence.meta) and label.key is None
                found |= {str(k) for k in sequence.meta if k not in RESERVED_META}
                values[sequence.name][dimension] = UNGROUPED
            else:
                used[label.key] += 1
                values[sequence.name][dimension] = label.value
        reports.append(DimensionReport(dimension, dict(used), tuple(missing), tuple(problems), tuple(sorted(found)),
                                       without_meta, without_key))
    labels = {name: (v["medium"], v["case"]) for name, v in values.items()}
    return Grouping(labels, tuple(reports))
