"""Throughput benchmarks of the simulator and of the peer engines it is compared with."""

__all__ = []
