"""Scenario files, the closed-loop runner, run metrics and reports."""
