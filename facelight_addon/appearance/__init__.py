"""The texture-space appearance fit: texels, terms, solver, specular, the `fit` command."""
