"""What is made from a finished run: metrics.json, report.png and the replay check."""
