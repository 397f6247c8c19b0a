"""Offscreen rendering of a scene's mesh (moderngl, EGL): colour and depth at given poses."""
