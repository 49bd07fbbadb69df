"""Inspection tools (installed as warp_tumbler.viz), imported only when asked for.

rerun-sdk is an optional extra (`pip install -e '.[viz]'`). Only rerun_logger and blueprint import
it, each through ``require_rerun`` so that a missing install is a UserError that says how to get
it; colors, monitors and target are plain numpy and argparse and import without it.

Modules: target (the ``--rerun`` option), colors (the speed colour map), monitors (bed angle and
kinetic energy of a snapshot), blueprint (the viewer's default layout), rerun_logger (streams a
run into Rerun). The XDMF file for ParaView is warp_tumbler.xdmf: it needs no viewer.
"""

MIN_RERUN_VERSION = (0, 41)
INSTALL_HINT = "pip install -e '.[viz]'  (or: pip install 'rerun-sdk>=0.41')"


def require_rerun():
    """The rerun module, or a UserError saying how to install it."""
    from warp_tumbler.errors import UserError

    try:
        import rerun
    except ImportError:
        raise UserError(f"the Rerun viewer needs rerun-sdk, which is not installed: {INSTALL_HINT}") from None
    version = tuple(int(part) for part in rerun.__version__.split(".")[:2] if part.isdigit())
    if version < MIN_RERUN_VERSION:
        raise UserError(f"rerun-sdk {rerun.__version__} is too old (need >= 0.41): {INSTALL_HINT}")
    return rerun
