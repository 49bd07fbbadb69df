"""warp-tumbler: particle-resolved granular flow in a rotating drum, dry and liquid-immersed, on NVIDIA Warp."""

__version__ = "0.1.0"
