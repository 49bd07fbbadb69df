"""One block of an M-member air_5rpm ensemble's DEM substeps between cuProfilerStart/Stop, for Nsight
Compute: occupancy, stall reasons and pipe use of dem_substep as the ensemble runs it (settled, then
0.05 s of rotation first). Usage, on a GPU machine with ncu:

    ncu --profile-from-start off --kernel-name regex:dem_substep --launch-count 1 --set detailed \\
        python3 benchmarks/ncu_substep.py 256 [LANESxSPHERES_PER_BLOCK[:REGISTER_CAP]]
"""

import ctypes
import sys
import time

import warp as wp

from bench_dem import apply_lanes, parse_layouts  # noqa: E402  (a sibling script module)

from warp_tumbler.config import load_config
from warp_tumbler.ensemble import build_ensemble
from warp_tumbler.simulation import Simulation

members = int(sys.argv[1])
cfg = load_config("air_5rpm", {"run.substeps_per_launch": 100})
sim = Simulation(cfg, device="cuda:0", use_graph=False, ensemble=build_ensemble(cfg, members=members))
start = time.perf_counter()
sim.settle()
print(f"settled {members} members in {time.perf_counter() - start:.1f} s", flush=True)
if len(sys.argv) > 2:
    apply_lanes(sim, *parse_layouts(sys.argv[2])[0])
sim.stepper.advance(max(1, round(0.05 / sim.plan.block_time)))
wp.synchronize()
print("layout", sim.stepper.contact_lanes, sim.stepper.contact_group, sim.stepper.contact_max_registers, flush=True)
cuda = ctypes.CDLL("libcuda.so.1")
cuda.cuProfilerStart()
sim.stepper.issue_block()
wp.synchronize()
cuda.cuProfilerStop()
