"""Recorder: every key of the cell into MCAP files Foxglove opens natively (docs/recordings.md)."""
