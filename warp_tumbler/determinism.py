"""Opt-in run-to-run deterministic liquid step on CUDA (docs/notes/deterministic_liquid.md).

On CUDA several liquid kernels sum floats with wp.atomic_add in whatever order threads arrive
(solid fraction, volume force, marker spreading, per-sphere moments and reactions), so two runs of
one scene differ by rounding. Warp's DeterministicMode.RUN_TO_RUN turns each such atomic into a
record that is sorted by (destination, thread) and reduced in that order after the kernel:
bit-identical repeats on one GPU architecture, at the cost of the record buffers and a sort per
launch (captured graphs included). The pressure solver's dots no longer need it: their blocks write
partials that are summed in a fixed order (kernels/pressure.py PARTIALS), so kernels/pressure.py
and kernels/multigrid.py are deterministic as they are and stay out of the mode.

On the CPU Warp compiles the same atomics unchanged (its deterministic code is all under
``#ifdef __CUDA_ARCH__``; CPU kernels run their threads in order), so a CPU run is bit-identical
with or without the mode. The module hash still changes, so the CPU compiles a second variant.
"""

import warp as wp

from warp_tumbler.kernels import coupling, ibm

# The Warp modules whose float sums go through atomic_add, each with its per-thread record bound
# (0: Warp's own, see below). Left out on purpose:
# - kernels/pressure.py and kernels/multigrid.py: no float atomics (block partials summed in block
#   order, pressure.py PARTIALS), so run-to-run deterministic as they are; the mode would only
#   change their hashes (a recompile) and give nothing.
# - kernels/grid.py: its only atomics are the max/min of stability_extrema, order-independent.
# - kernels/dem.py: its forces are gathers over sorted neighbour lists (already bit for bit); its
#   atomics are integer (bin_spheres' slot counter, the contact count). Deterministic mode would
#   turn bin_spheres into a count/scan/replay two-pass launch for nothing: the neighbour lists
#   built from the cells are sorted anyway.
#
# Record bound. Warp bounds a kernel's records per thread and target array by counting its atomic
# call sites (a site inside a loop with a run-time trip count counts once), and allocates a record
# pool of launch threads x that bound per target (filled through one shared counter). The marker
# spread (ibm.spread_component, one thread per marker) has one site inside three run-time loops of
# delta_width(): up to 4 x 4 x 4 = 64 shares per marker and component for the Peskin 4-point
# kernel (27 for Roma 3-point). Outside graph capture an overflow raises WarpDeterminismError;
# inside a captured graph (our step loop) it is not reported unless wp.config.deterministic_debug
# is on, and the records past the pool are lost, so the bound must hold: 64. Every other
# atomic kernel issues a fixed number per thread that Warp counts itself (at most 8, the
# per-sphere moments). The spread sits in a module of its own (ibm.SPREAD_MODULE) because the
# bound is per module and, in a captured graph, each launch sorts its whole pool: 64 for every
# kernel of ibm.py would sort 8 to 64 times more records than they can emit.
SPREAD_MAX_RECORDS = 4 * 4 * 4
MODULE_RECORD_BOUNDS = {
    ibm.__name__: 0,
    ibm.SPREAD_MODULE: SPREAD_MAX_RECORDS,
    coupling.__name__: 0,
}

MODES = {
    "off": wp.DeterministicMode.NOT_GUARANTEED,  # Warp's default (tests switch back to it)
    "run_to_run": wp.DeterministicMode.RUN_TO_RUN,
    "gpu_to_gpu": wp.DeterministicMode.GPU_TO_GPU,
}


def enable_deterministic(mode: str = "run_to_run") -> None:
    """Compile the liquid kernel modules in Warp's deterministic mode ``mode`` (a key of MODES;
    "off" goes back to Warp's default).

    Call before the first launch and before a simulation is built: a graph captured earlier keeps the
    kernels it captured. (The option is part of each module's hash, so a module already loaded is
    recompiled on its next launch.) Calling it again with the same mode changes nothing."""
    det = MODES[mode]
    for name, bound in MODULE_RECORD_BOUNDS.items():
        wanted = {"deterministic": det, "deterministic_max_records": bound if mode != "off" else 0}
        options = wp.get_module_options(name)
        if any(options.get(key) != value for key, value in wanted.items()):
            wp.set_module_options(wanted, module=name)


def deterministic_mode() -> str:
    """The mode the liquid kernels compile in now ("off", "run_to_run", ...), read from the ibm
    module (wp.config.deterministic set before the modules were made shows here too)."""
    det = wp.get_module_options(ibm)["deterministic"]
    return next(name for name, value in MODES.items() if value == det)
