"""Synthetic worlds shared by the tests and the benchmarks (no bpy): parametrized light rigs
with analytic mirror-sphere and face photos whose ground truth is exact (`rigs`)."""
