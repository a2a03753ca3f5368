"""Visualisation of rollouts: OBJ/PLY frame sequences, PNG strips and MP4 videos."""

from clothgrad.viz.frames import render_strip, render_video, write_frames

__all__ = ["render_strip", "render_video", "write_frames"]
