"""Shared fixtures: compiled rollouts are built once per session."""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
