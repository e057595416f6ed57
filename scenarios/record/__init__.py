"""What a run writes as it goes: the run folder, the append-only MCAP log, the recorder and the overlay
video."""
