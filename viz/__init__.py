"""Inspection tools (installed as warp_tumbler.viz), imported only when asked for.

rerun-sdk is an optional extra (`pip install -e '.[viz]'`); nothing else in the package imports it.
"""
