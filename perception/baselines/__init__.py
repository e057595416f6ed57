"""Trackers to compare against: classical (no learning) ones live here; learned ablations are
configurations of the main model."""
