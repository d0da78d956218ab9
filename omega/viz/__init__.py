"""Seeing what happens: rollout videos rendered with ``mujoco.Renderer``.

Rendering needs an OpenGL backend, chosen by ``MUJOCO_GL`` before mujoco is imported: ``egl`` on a
GPU machine, ``osmesa`` on a CPU machine (Debian/Ubuntu: ``apt-get install libosmesa6``).
"""

from omega.viz.video import FrameText, gl_available, render_frames, save_gif

__all__ = ["FrameText", "gl_available", "render_frames", "save_gif"]
