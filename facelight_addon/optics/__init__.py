"""Polarization (Stokes, Mueller), the skin's reflectance, subsurface scattering."""
