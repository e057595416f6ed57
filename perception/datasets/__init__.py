"""Datasets: the GOT-10k folder format (reader and writer)."""
