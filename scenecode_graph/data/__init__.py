"""Data sources: the synthetic indoor world and loaders of real datasets, all yielding Frames."""
from .frame import Frame, FrameSource

__all__ = ["Frame", "FrameSource"]
