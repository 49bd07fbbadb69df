"""Warp kernels (installed as warp_tumbler.kernels): only device code lives here.

Each module is small @wp.func pieces composed into short kernels; every kernel runs on the CPU
device (tests, CI) and on CUDA (production) unchanged.
"""
