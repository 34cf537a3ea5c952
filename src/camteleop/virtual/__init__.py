"""The virtual operator: a scripted person in front of a simulated RGB-D camera.

It stands in for a real operator where no camera (or no person) is available: the demo, benchmarks of the
non-model stages and end-to-end tests. Frames carry a rendered ArUco marker and depth with sensor-like noise,
and the scripted trackers hand the pipeline the wrist pixel and the 21 hand landmarks through the same
interfaces MediaPipe implements, so everything downstream runs exactly as with a real camera.
"""
