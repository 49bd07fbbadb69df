"""The DEM substep kernel's registers per thread, as CUDA compiles it, and what they let an SM hold:
a check that needs no GPU (Warp's NVRTC compiles the PTX here, ptxas from a CUDA toolkit assembles
it). Prints per layout (lanes x spheres per block), lubrication film (compiled out of a dry scene's
kernel) and register cap: registers, spill bytes, shared memory, and resident warps and threads per
SM on the chosen card (sm_90: H100/H200, 65536 registers, 64 warps and 32 blocks per SM). A one-lane
launch is a block of 256 threads.

    python benchmarks/kernel_registers.py                       # the layouts, dry and wet, no cap
    python benchmarks/kernel_registers.py --layouts 1x1,4x32 --caps none,128,96 --film off

ptxas older than Warp's NVRTC refuses the PTX's .version; the PTX is then relabelled to the version
ptxas names (the instructions are those of sm_90, which both know).
"""

from __future__ import annotations

import argparse
import glob
import math
import re
import shutil
import subprocess
import sys
import tempfile

import warp as wp

REGISTERS_PER_SM = 65536
MAX_WARPS_PER_SM = 64
MAX_BLOCKS_PER_SM = 32
REGISTER_GRANULE = 8  # per thread (256 per warp)


def assemble(ptx_path: str, arch: int) -> str:
    """ptxas -v's report of one PTX file (relabelled once if ptxas is older than the PTX)."""
    text = open(ptx_path).read()
    for _ in range(2):
        with tempfile.NamedTemporaryFile("w", suffix=".ptx", delete=False) as f:
            f.write(text)
        done = subprocess.run(["ptxas", f"-arch=sm_{arch}", "-v", f.name, "-o", f.name + ".cubin"],
                              capture_output=True, text=True)
        newest = re.search(r"current version is '([0-9.]+)'", done.stderr)
        if done.returncode == 0 or not newest:
            return done.stderr
        text = re.sub(r"^\.version [0-9.]+", f".version {newest.group(1)}", text, count=1, flags=re.M)
    return done.stderr


def resident(registers: int, block_threads: int) -> tuple[int, int]:
    """Warps and threads one SM holds for a block size and a per-thread register count."""
    per_warp = math.ceil(registers / REGISTER_GRANULE) * REGISTER_GRANULE * 32
    warps_per_block = math.ceil(block_threads / 32)
    blocks = min(MAX_BLOCKS_PER_SM, (REGISTERS_PER_SM // per_warp) // warps_per_block,
                 MAX_WARPS_PER_SM // warps_per_block)
    return blocks * warps_per_block, blocks * block_threads


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--layouts", default="1x1,16x1,2x64,4x32,8x16,16x8")
    p.add_argument("--caps", default="none", help="register caps, comma-separated ('none': the compiler's choice)")
    p.add_argument("--film", default="off,on", help="the lubrication film compiled in (on) or out (off, dry scenes)")
    p.add_argument("--arch", type=int, default=90)
    args = p.parse_args(argv)
    if shutil.which("ptxas") is None:
        sys.exit("ptxas not found: install a CUDA toolkit (nvcc) to assemble the PTX")
    wp.config.log_level = wp.LOG_ERROR  # no banner
    wp.init()
    from warp_tumbler.kernels import dem

    print(f"sm_{args.arch}, warp {wp.config.version}")
    print(f"{'layout':>7} {'film':>4} {'cap':>5} {'registers':>9} {'spill B':>8} {'smem B':>7} {'block':>6} {'warps/SM':>9} {'threads/SM':>10}")
    for item in args.layouts.split(","):
        lanes, group = (int(v) for v in item.split("x"))
        for film, cap_text in ((f, c) for f in args.film.split(",") for c in args.caps.split(",")):
            cap = None if cap_text == "none" else int(cap_text)
            kernel = dem.make_dem_substep(lanes, group, cap, lubrication=film == "on")
            block = lanes * group if (lanes, group) != (1, 1) else 256
            kernel.module.options["block_dim"] = block
            with tempfile.TemporaryDirectory() as folder:
                wp.compile_aot_module(kernel.module, arch=args.arch, module_dir=folder, use_ptx=True)
                report = assemble(glob.glob(folder + "/*.ptx")[0], args.arch)
            registers = int(re.search(r"Used (\d+) registers", report).group(1))
            spills = sum(int(v) for v in re.findall(r"(\d+) bytes spill stores", report))
            smem = re.search(r"(\d+) bytes smem", report)
            warps, threads = resident(registers, block)
            print(f"{item:>7} {film:>4} {cap_text:>5} {registers:>9} {spills:>8} {int(smem.group(1)) if smem else 0:>7} "
                  f"{block:>6} {warps:>9} {threads:>10}")


if __name__ == "__main__":
    main()
