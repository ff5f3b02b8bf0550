"""Rotations and safe numerics shared by every layer."""
