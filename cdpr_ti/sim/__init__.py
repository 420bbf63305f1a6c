"""Simulator core: pure numerics, no I/O."""

import os

# Keep Taichi's start-up banner off stdout (command output may be parsed).
os.environ.setdefault("ENABLE_TAICHI_HEADER_PRINT", "False")
