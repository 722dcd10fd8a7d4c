"""Warp kernels of radarmap (installed as ``radarmap.kernels``)."""
