"""The forward model: parametric containers, scenes, D435-like rendering and sensor noise.

What ``fillmass synth`` draws and renders, with exact ground truth. The reconstruction modules
(clouds, masks, fits) sit beside this package in :mod:`recon` and never import it except in
tests and benchmarks: they see only what a real recording holds.
"""
