"""Benchmarks behind `camteleop bench ...`: each returns plain-JSON figures."""
