"""Fault-injection tools for tests and benchmarks: a delaying TCP proxy and network-namespace pairs."""
