"""Evaluation: pysot-style metrics, tracker runs over datasets, the paper's tables and plots."""
