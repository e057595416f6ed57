"""The tracker in the loop: every backend gives `init(frame, box)`, `observe(frame) -> TipObservation`
and `recentre(box)`. `image.py` wraps the image trackers (MambaXCTrack, NCC); `background.py` runs a
tracker off the control thread (a thread, or its own process) for real-time runs."""
