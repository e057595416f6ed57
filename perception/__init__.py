"""MambaXCTrack tip tracker, streaming tracker API, datasets, training and evaluation."""
