"""Benchmarks run by `mvg-ros bench ...`: each line ends in machine-readable key=value pairs."""
