"""Camera-side perception: calibration, trackers, depth, filtering, orientation, gestures, pipeline."""
