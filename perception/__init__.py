"""MambaXCTrack tip tracker, streaming tracker API, datasets, training and evaluation."""
# before anything here loads torch: its OpenMP workers must sleep, not spin, when idle (see threads.py)
from needle.perception import threads as _threads  # noqa: F401
