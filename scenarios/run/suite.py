"""Scenario suites: `needle run --suite NAME` runs a set of scenarios and writes a comparison table.

A suite file (scenarios/suites/NAME.toml, or any path) is TOML:

    name = "comparison"
    base = "default"                 # the embedded default scenario, or a scenario file (relative path)
    estimators = ["fused", "open_loop", "tracker_only"]   # each scenario once per estimator
    seeds = [0, 3, 4]                # optional: each scenario once per seed as well (the runs' own seed otherwise)
    [overrides]                      # merged into the base scenario for every run
    tracker = { kind = "simulated" }
    [grid]                           # the cartesian product of dotted keys
    "world.medium" = ["phantom", "tissue"]
    [[runs]]                         # or explicit runs: a name plus overrides
    name = "occluded-2s"
    injections = [{ kind = "tip_invisible", t = 10.0, duration = 2.0 }]

Each run is validated as a Scenario before anything runs, so a bad suite fails at once.
"""
from __future__ import annotations

import itertools
import json
import statistics
import sys
import time
import tomllib
from pathlib import Path
from typing import Any

from pydantic import Field

from needle.config import StrictModel, deep_merge, read_toml, validate
from needle.errors import ConfigError
from needle.scenarios.record.run_folder import folder_name, new_run_folder
from needle.scenarios.schema import DEFAULT_SCENARIO, SCENARIO_DIR, Scenario

SUITE_DIR = SCENARIO_DIR / "suites"
SEED_MARK = "__seed"          # a run repeated per seed is named <run>__seed<N>__<estimator>


class SuiteRun(StrictModel):
    model_config = StrictModel.model_config | {"extra": "allow"}
    name: str


class SuiteFile(StrictModel):
    name: str
    description: str = ""
    base: str = "default"
    estimators: tuple[str, ...] = ("fused",)
    seeds: tuple[int, ...] = Field((), description="run every scenario once per seed (each run's own seed if empty)")
    overrides: dict[str, Any] = Field(default_factory=dict)
    grid: dict[str, list] = Field(default_factory=dict)
    runs: tuple[SuiteRun, ...] = ()


def _set(data: dict, dotted: str, value) -> dict:
    keys = dotted.split(".")
    patch: dict = {}
    node = patch
    for key in keys[:-1]:
        node = node.setdefault(key, {})
    node[keys[-1]] = value
    return deep_merge(data, patch)


def _label(value) -> str:
    text = f"{value:g}" if isinstance(value, float) else str(value)
    return text.replace(".", "p").replace("-", "m").replace("/", "_")


def find_suite(name: str) -> Path:
    path = Path(name)
    if path.suffix == ".toml" and path.is_file():
        return path
    candidate = SUITE_DIR / f"{name}.toml"
    if candidate.is_file():
        return candidate
    known = ", ".join(sorted(p.stem for p in SUITE_DIR.glob("*.toml")))
    raise ConfigError(f"--suite {name}: no such suite (known: {known}; or give a suite .toml file)")


def expand(path: Path) -> tuple[SuiteFile, list[tuple[str, Scenario]]]:
    """The suite's (run name, scenario) pairs, every one validated."""
    suite = validate(SuiteFile, read_toml(path), source=str(path))
    if suite.base == "default":
        base = tomllib.loads(DEFAULT_SCENARIO.read_text())
    else:
        base = read_toml((path.parent / suite.base).resolve())
    base = deep_merge(base, suite.overrides)
    variants: list[tuple[str, dict]] = []
    if suite.grid:
        keys = list(suite.grid)
        for values in itertools.product(*(suite.grid[k] for k in keys)):
            data = base
            for key, value in zip(keys, values):
                data = _set(data, key, value)
            variants.append(("_".join(_label(v) for v in values), data))
    for run in suite.runs:
        extra = run.model_dump(exclude={"name"})
        variants.append((run.name, deep_merge(base, extra)))
    if not variants:
        variants.append((suite.name, base))
    if suite.seeds:
        variants = [(f"{name}{SEED_MARK}{seed}", _set(data, "seed", seed)) for name, data in variants for seed in suite.seeds]
    scenarios = []
    for name, data in variants:
        for estimator in suite.estimators:
            data_e = _set(_set(data, "compare.estimator", estimator), "name", f"{name}__{estimator}")
            scenarios.append((f"{name}__{estimator}", validate(Scenario, data_e, source=f"{path} run '{name}'")))
    _refuse_shared_folders(path, [run_name for run_name, _ in scenarios])
    return suite, scenarios


def _refuse_shared_folders(path: Path, names: list[str]) -> None:
    """Two runs whose names give the same run folder would cross their records: refused at load."""
    seen: dict[str, str] = {}
    for name in names:
        folder = folder_name(name)
        if folder in seen:
            raise ConfigError(f"{path}: runs '{seen[folder]}' and '{name}' would share the run folder '{folder}': "
                              "give each run its own name")
        seen[folder] = name


ROW_KEYS = ("scenario", "estimator", "seed", "end_reason", "along_path_mm", "hold_along_mm", "hold_along_max_mm",
            "overshoot_mm", "in_beam_pct", "in_beam_outside_search_pct", "search_pct", "estimate_rms_mm",
            "reacquire_s", "resume_s", "elevation_1s_mm", "drift_losses", "limit_violations", "wall_s")
# Per-estimator summary over the suite's scenarios: (column, how the runs are combined).
SUMMARY = (("hold_along_mm", "median abs"), ("hold_along_max_mm", "max"), ("overshoot_mm", "max"),
           ("in_beam_pct", "mean"), ("in_beam_outside_search_pct", "mean"), ("search_pct", "mean"),
           ("estimate_rms_mm", "mean"), ("reacquire_s", "max"), ("resume_s", "max"), ("elevation_1s_mm", "max"),
           ("drift_losses", "sum"))


# Per scenario over its seeds (a suite with `seeds`): the comparison one seed cannot make.
PER_SCENARIO = (("hold_along_mm", "median abs"), ("hold_along_max_mm", "max"), ("in_beam_pct", "mean"),
                ("estimate_rms_mm", "mean"), ("elevation_1s_mm", "max"), ("drift_losses", "sum"))


def summarise(name: str, scenario: Scenario, metrics: dict, wall: float) -> dict:
    """One table row: targeting at the last frame and over the final hold (against the target where
    the tissue has it), overshoot, the tip in the beam (overall and outside searches), searching, the
    estimate's error, the slowest re-acquisition after an occlusion ends and the slowest resumption of
    the loop after one ("n/a" for an estimator that never tracks), the worst elevation error 1 s after
    a re-acquisition, and the losses that drift caused (the tip left the beam with no occluder)."""
    targeting = metrics.get("targeting", {})
    hold = metrics.get("targeting_hold", {})
    losses = metrics.get("tracking_losses", [])

    def slowest(key):
        times = [loss.get(key) for loss in losses if loss.get("cause") == "occluded"]
        if any(value == "n/a" for value in times):
            return "n/a"
        known = [value for value in times if value is not None]
        return max(known) if known else None

    def pct(key):
        value = metrics.get(key)
        return None if value is None else 100 * value

    variant = name.rsplit("__", 1)[0]
    repeat = f"{SEED_MARK}{scenario.seed}"
    variant = variant[:-len(repeat)] if variant.endswith(repeat) else variant
    return {"scenario": variant, "estimator": scenario.compare.estimator, "seed": scenario.seed,
            "end_reason": metrics.get("end_reason"), "along_path_mm": targeting.get("along_path_mm"),
            "total_mm": targeting.get("total_mm"), "hold_along_mm": hold.get("along_path_mean_mm"),
            "hold_along_max_mm": hold.get("along_path_abs_max_mm"), "overshoot_mm": metrics.get("overshoot_mm"),
            "in_beam_pct": pct("tip_in_beam_fraction"), "in_beam_outside_search_pct": pct("tip_in_beam_outside_search_fraction"),
            "search_pct": pct("search_fraction"), "estimate_rms_mm": metrics.get("estimate_error_mm", {}).get("rms"),
            "limit_violations": metrics.get("limit_violations"), "reacquire_s": slowest("time_to_reacquire_s"),
            "resume_s": slowest("time_to_resume_s"),
            "elevation_1s_mm": metrics.get("elevation_error_after_reacquire_mm"),
            "drift_losses": metrics.get("losses_by_cause", {}).get("out_of_beam", 0), "wall_s": wall}


def _cell(key, value) -> str:
    if value is None:
        return "-"
    if isinstance(value, float):
        return f"{value:+.2f}" if key in ("along_path_mm", "hold_along_mm") else f"{value:.2f}"
    return str(value)


def _markdown(keys, rows) -> list[str]:
    lines = ["| " + " | ".join(keys) + " |", "|" + "---|" * len(keys)]
    return lines + ["| " + " | ".join(_cell(k, r.get(k)) for k in keys) + " |" for r in rows]


def _combine(values, how: str):
    present = [v for v in values if v is not None]
    if present and all(v == "n/a" for v in present):
        # open loop: a run whose every loss was drift (no occlusion to time) has none, the others n/a
        return "n/a"
    values = [v for v in values if isinstance(v, (int, float))]
    if not values:
        return None
    if how == "median abs":
        return float(statistics.median(abs(v) for v in values))
    if how == "max":
        return float(max(values))
    if how == "sum":
        return float(sum(values))
    return float(sum(values) / len(values))


def _summary_row(scenario, estimator: str, mine: list[dict], columns) -> dict:
    head = {} if scenario is None else {"scenario": scenario}
    return head | {"estimator": estimator, "runs": len(mine),
                   "reached": sum(r["end_reason"] in ("target reached", "retracted") for r in mine),
                   **{f"{key} ({how})": _combine([r.get(key) for r in mine], how) for key, how in columns}}


def table(rows: list[dict]) -> str:
    """A table per scenario (one row per estimator and seed), with several seeds a table of each
    scenario's estimators over its seeds, then the per-estimator summary over every run."""
    lines: list[str] = []
    scenarios = list(dict.fromkeys(row["scenario"] for row in rows))
    for name in scenarios:
        lines += [f"### {name}", ""] + _markdown(ROW_KEYS[1:], [r for r in rows if r["scenario"] == name]) + [""]
    estimators = list(dict.fromkeys(row["estimator"] for row in rows))
    if len({row.get("seed") for row in rows}) > 1:
        lines += ["### per scenario over its seeds", ""] + _markdown(
            ["scenario", "estimator", "runs", "reached"] + [f"{k} ({h})" for k, h in PER_SCENARIO],
            [_summary_row(name, estimator, [r for r in rows if r["scenario"] == name and r["estimator"] == estimator],
                          PER_SCENARIO) for name in scenarios for estimator in estimators]) + [""]
    summary = []
    for estimator in estimators:
        summary.append(_summary_row(None, estimator, [r for r in rows if r["estimator"] == estimator], SUMMARY))
    lines += ["### over the suite", ""] + _markdown(["estimator", "runs", "reached"] + [f"{k} ({h})" for k, h in SUMMARY],
                                                   summary)
    by_estimator: dict[str, list[float]] = {}
    for row in rows:
        if row["along_path_mm"] is not None:
            by_estimator.setdefault(row["estimator"], []).append(abs(row["along_path_mm"]))
    lines.append("")
    lines.append("Mean |along-path targeting error| at the last frame per estimator: " + ", ".join(
        f"{k} {sum(v) / len(v):.2f} mm ({len(v)} runs)" for k, v in by_estimator.items()))
    return "\n".join(lines)


def checked(name: str) -> tuple[SuiteFile, list[tuple[str, Scenario]]]:
    """The suite's runs, each validated and checked as `needle run --check` does (nothing runs, no
    folder is made); the first problem is a ConfigError that names the run."""
    from needle.scenarios.run.checks import check_scenario

    path = find_suite(name)
    suite, scenarios = expand(path)
    for run_name, scenario in scenarios:
        try:
            check_scenario(scenario)
        except ConfigError as error:
            raise ConfigError(f"{path} run '{run_name}': {error}") from None
    return suite, scenarios


def check_suite(name: str, json_output: bool = False) -> int:
    from needle.commands.common import emit_json

    suite, scenarios = checked(name)
    if json_output:
        emit_json({"suite": suite.name, "ok": True, "runs": [run_name for run_name, _ in scenarios]})
    else:
        print(f"suite {suite.name}: OK: {len(scenarios)} run(s) validated, every target reachable and followable, "
              f"every injection inside its run")
    return 0


def run_suite(name: str, out: Path | None, checkpoint: Path | None, json_output: bool = False) -> int:
    from needle.commands.common import emit_json, prepare_out
    from needle.commands.run import refuse_busy_bus
    from needle.scenarios.run.runner import run_scenario
    from needle.scenarios.run.stop_signals import raise_if_stopped

    suite, scenarios = checked(name)
    for _, scenario in scenarios:
        refuse_busy_bus(scenario)               # a CAN port another run holds: refused before any folder
    out = prepare_out(out) if out is not None else new_run_folder(Path("runs"), f"suite-{suite.name}")
    rows = []
    for index, (run_name, scenario) in enumerate(scenarios, start=1):
        raise_if_stopped()      # a signal that came while the last run was writing its end
        if not json_output:
            sys.stderr.write(f"[{index}/{len(scenarios)}] {run_name}\n")
        started = time.monotonic()
        result = run_scenario(scenario, out / folder_name(run_name), checkpoint)
        rows.append(summarise(run_name, scenario, result.metrics, time.monotonic() - started))
        (out / "suite.json").write_text(json.dumps({"suite": suite.name, "rows": rows}, indent=2) + "\n")
    text = table(rows)
    (out / "comparison.md").write_text(f"# Suite {suite.name}\n\n{suite.description}\n\n{text}\n")
    if json_output:
        emit_json({"suite": suite.name, "rows": rows})
    else:
        print(text)
        print(f"\nwrote {out / 'comparison.md'} and {out / 'suite.json'}")
    missed = [row["scenario"] + "__" + row["estimator"] for row in rows if row["end_reason"] not in ("target reached", "retracted")]
    if missed:
        sys.stderr.write(f"suite {suite.name}: {len(missed)} of {len(rows)} run(s) did not reach the target: "
                         f"{', '.join(missed)} (see each run's metrics.json 'outcome')\n")
        return 1
    return 0
