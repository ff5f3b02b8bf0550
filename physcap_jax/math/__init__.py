"""Rotations and safe numerics shared by every layer."""

__all__: list[str] = []
