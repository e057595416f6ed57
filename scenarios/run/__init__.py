"""Running a scenario: the runner's wiring, the clock policy (sim / real time), the bench calibration,
fault injections, stop signals and suites."""
