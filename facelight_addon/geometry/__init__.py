"""Cameras, the triangle mesh and its ray casting."""
