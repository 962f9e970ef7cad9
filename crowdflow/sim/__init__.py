"""What-if simulation on the CrowdMPM engine: scene files, geometry edits, timed events, runs, outputs."""
