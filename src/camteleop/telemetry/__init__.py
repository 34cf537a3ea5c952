"""Telemetry: overlays, video, recording of runs and their reports."""
