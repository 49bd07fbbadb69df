"""The DEM stepper: one block of substeps as a fixed sequence of launches, replayed as a graph.

A block is `substeps` DEM substeps (even, for the ping-pong buffers). Every
`neighbour_check_interval` substeps a conditional node rebuilds the Verlet list if some sphere
has moved more than the rebuild distance; the rebuild (bin into a uniform cell grid, build the
list, adopt it) is four plain kernels on the device, so a block never waits on the host. At the
end of the block the step counter moves on.

On CUDA the block is captured once and replayed with wp.capture_launch; on the CPU the same
capture works (Warp >= 1.13) and removes the Python launch cost.
"""

from __future__ import annotations

import math

import numpy as np
import warp as wp

from warp_tumbler.kernels import dem as dem_kernels
from warp_tumbler.dem_model import DemModel, DemState


def cell_grid(model: DemModel) -> dem_kernels.CellGrid:
    """Cells of at least one search radius over the drum's bounding box, with a cell of margin (one
    copy of the grid per member)."""
    width = model.search_radius
    lower = np.array([-model.drum.radius - width, -model.drum.radius - width, -width])
    upper = np.array([model.drum.radius + width, model.drum.radius + width, model.drum.width + width])
    grid = dem_kernels.CellGrid()
    grid.origin = wp.vec3d(*lower)
    grid.cell_width = width
    dims = np.maximum(1, np.ceil((upper - lower) / width)).astype(int)
    grid.dims = wp.vec3i(*dims)
    grid.cells_per_member = int(np.prod(dims))
    return grid


def cell_capacity(model: DemModel) -> int:
    """Spheres a cell can hold: centres at least ~1.9 r_min apart in a cube of one search radius."""
    radius = model.particle_radius.numpy()
    if radius.size == 0:
        return 1
    per_axis = math.floor(model.search_radius / (1.9 * float(radius.min()))) + 1
    return int(max(8, per_axis**3))


# lanes x spheres up to which dem_substep gives each sphere its own block of 16 lanes (contact_layout)
CONTACT_THREADS_BUDGET = 65536
# (lanes, spheres per block) past that budget: large drums and large ensembles
LARGE_LAYOUT = (1, 1)


def contact_layout(particle_count: int, device) -> tuple[int, int]:
    """(lanes per sphere, spheres per block) of dem_substep (kernels/dem.py make_dem_substep).
    A small bed cannot fill a GPU, and one thread's walk over its ~10 contacts is a long dependent
    chain, so each sphere gets a block of 16 lanes while 16 x spheres stays within
    CONTACT_THREADS_BUDGET (docs/BENCHMARKS.md, DEM). Past it LARGE_LAYOUT: one tiny block per sphere
    would run out of the SMs' block slots first (an ensemble of 64 drums at 2 lanes, one sphere per
    block, ran 2.5x slower than 128 at one lane: docs/BENCHMARKS.md, Ensembles). The CPU always gets
    one thread per sphere (a CPU block is one lane anyway)."""
    if not wp.get_device(device).is_cuda:
        return 1, 1
    lanes = dem_kernels.MAX_CONTACT_LANES
    return (lanes, 1) if lanes * particle_count <= CONTACT_THREADS_BUDGET else LARGE_LAYOUT


class GraphStepper:
    """Replays `issue_block` (the launches of one block) as a captured graph, or issues it eagerly."""

    device: str
    use_graph: bool
    graph = None

    def issue_block(self):
        raise NotImplementedError

    def capture(self):
        with wp.ScopedCapture(device=self.device) as cap:
            self.issue_block()
        self.graph = cap.graph

    def advance(self, blocks: int = 1):
        """Advance by `blocks` blocks; launches only, no host synchronisation."""
        if self.use_graph and self.graph is None:
            self.capture()
        for _ in range(blocks):
            if self.use_graph:
                wp.capture_launch(self.graph)
            else:
                self.issue_block()


class Stepper(GraphStepper):
    """What Simulation runs, whatever the scene: DEMStepper (dry) and liquid.LiquidStepper.

    Besides advance / block_time / time: `dem`, the DEM stepper whose flags, peak speeds, contact
    count and overlap record a slot reads; the arrays a slot reads and a checkpoint holds; the
    fields a snapshot and /scene add; and the checks of what the scene adds to the DEM. The
    defaults here are a dry scene's (nothing added).
    """

    dem: DEMStepper
    unstable_step_advice = ""
    """What the message of a non-finite state adds to the DEM's advice."""
    implicit_viscosity = False
    """The liquid's viscous term Crank-Nicolson (its solves' counters are snapshot fields)."""

    def readout_arrays(self) -> tuple[dict, dict]:
        """(every slot, recorded slots only): name -> device array a slot copies to the host,
        besides the DEM state."""
        return {}, {}

    def enqueue_recorded_readout(self):
        """Launch what fills the recorded-only read-out arrays (on the stream, before their copy)."""

    def checkpoint_arrays(self) -> dict:
        """name -> device array of everything a later step reads ("dem/..." and the scene's own)."""
        return self.dem.state_arrays()

    def midplane_geometry(self) -> tuple | None:
        """(ny, nx, origin, spacing) of the liquid's mid-plane snapshots (output.snapshot_fields)."""
        return None

    def snapshot_values(self, readout: dict) -> dict:
        """The snapshot fields this stepper adds, from a recorded slot's read-out."""
        return {}

    def metadata(self) -> dict:
        """/scene attributes this stepper adds."""
        return {}

    def nonfinite_locations(self, readout: dict) -> list[str]:
        """Where the state the scene adds to the DEM is non-finite, if a slot's flags say so."""
        return []

    def check_limits(self, readout: dict, during: str):
        """Raise SimulationError if a limit of what the scene adds was passed (after the DEM's checks)."""

    def start_run(self):
        """After the fill has settled, before t = 0."""

    def restored(self, *, retimed: bool):
        """After a checkpoint was put back; retimed: under another fluid step."""


class DEMStepper(Stepper):
    """Advances a DemState by blocks of DEM substeps (contact forces, walls, gravity, integration)."""

    def __init__(self, model: DemModel, state: DemState, *, substeps: int, use_graph: bool = True,
                 gravity: tuple | None = None, speed_limit=math.inf):
        if substeps < 2 or substeps % 2:
            raise ValueError(f"substeps = {substeps}: must be even and >= 2 (ping-pong buffers)")
        self.model = model
        self.state = state
        self.substeps = substeps
        self.device = model.device
        # in liquid the fluid solve carries gravity; the DEM then adds contact forces only
        self.gravity = wp.vec3(*(model.gravity if gravity is None else gravity))
        n, k = model.particle_count, model.max_neighbours
        self.search_radius = model.search_radius
        self.cells = cell_grid(model)
        cell_total = self.cells.cells_per_member * model.member_count
        self.cell_count = wp.zeros(cell_total, dtype=wp.int32, device=self.device)
        self.cell_members = wp.zeros((cell_total, cell_capacity(model)), dtype=wp.int32, device=self.device)
        self.scratch_partner = wp.full((k, n), -1, dtype=wp.int32, device=self.device)
        self.scratch_count = wp.zeros(n, dtype=wp.int32, device=self.device)
        self.scratch_spring = wp.zeros((k, n), dtype=wp.vec3, device=self.device)
        self.contact_total = wp.zeros(model.member_count, dtype=wp.int32, device=self.device)
        self.use_graph = use_graph
        # lanes per sphere and spheres per block of the substep kernel (contact_layout)
        self.contact_lanes, self.contact_group = contact_layout(n, self.device)
        self.contact_max_registers = None  # CUDA register cap of the substep kernel (None: the compiler's)
        # the sub-grid lubrication film only where a member's law has one (a dry scene compiles it out)
        self.contact_lubrication = any(law.lubrication_viscosity > 0.0
                                       for law in (*model.particle_laws, *model.wall_laws))
        # a sphere faster than its member's limit [m/s] raises FLAG_RUNAWAY (set before the block is captured)
        self.speed_limit_table = wp.zeros(model.member_count, dtype=float, device=self.device)
        self.speed_limit = speed_limit
        self.peak_speed = wp.zeros(n, dtype=float, device=self.device)  # [m/s] at block ends, per sphere
        self.rebuild_neighbours()

    @property
    def speed_limit(self) -> np.ndarray:
        """Each member's runaway speed [m/s], (M,)."""
        return self.speed_limit_table.numpy().astype(np.float64)

    @speed_limit.setter
    def speed_limit(self, limit):
        """One limit for every member, or one per member [m/s]."""
        limits = np.broadcast_to(np.asarray(limit, dtype=np.float64), (self.model.member_count,))
        self.speed_limit_table.assign(limits.astype(np.float32))

    # -- pieces ---------------------------------------------------------------------------------

    def rebuild_neighbours(self):
        """Build every member's Verlet list from the primary position buffer, keeping contact springs."""
        self.state.member_rebuild.fill_(1)
        self.rebuild_due_lists()

    def rebuild_due_lists(self):
        """Rebuild the lists of the members flagged in member_rebuild (what the graph's conditional
        node runs when any is), then lower the flags."""
        s, m = self.state, self.model
        wp.launch(dem_kernels.clear_cells, dim=self.cell_count.shape[0], device=self.device,
                  inputs=[self.cells.cells_per_member, s.member_rebuild], outputs=[self.cell_count])
        wp.launch(dem_kernels.bin_spheres, dim=m.particle_count, device=self.device,
                  inputs=[self.cells, s.position, m.particle_member, s.member_rebuild],
                  outputs=[self.cell_count, self.cell_members, s.status_flags])
        wp.launch(dem_kernels.build_neighbour_list, dim=m.particle_count, device=self.device,
                  inputs=[self.cells, self.cell_count, self.cell_members, s.position, m.particle_radius,
                          m.particle_member, s.member_rebuild, m.skin,
                          s.neighbour_partner, s.neighbour_count, s.tangential_spring],
                  outputs=[self.scratch_partner, self.scratch_count, self.scratch_spring,
                           s.position_at_build, s.status_flags])
        wp.launch(dem_kernels.adopt_neighbour_list, dim=m.particle_count, device=self.device,
                  inputs=[m.particle_member, s.member_rebuild, self.scratch_partner, self.scratch_count,
                          self.scratch_spring],
                  outputs=[s.neighbour_partner, s.neighbour_count, s.tangential_spring])
        wp.launch(dem_kernels.finish_rebuild, dim=m.member_count, device=self.device,
                  inputs=[s.member_rebuild, s.rebuild_flag])

    def _substep(self, substep_in_block: int, forward: bool):
        s, m = self.state, self.model
        src = (s.position, s.velocity, s.angular_velocity)
        dst = (s.position_alt, s.velocity_alt, s.angular_velocity_alt)
        if not forward:
            src, dst = dst, src
        arguments = dict(
            inputs=[*src, m.particle_radius, m.particle_inv_mass, m.particle_inv_inertia,
                    m.particle_member, s.member_active, s.neighbour_partner, s.neighbour_count, s.position_at_build,
                    m.particle_law_table, m.wall_law_table, m.drum, s.drum_drive, s.step_counter,
                    substep_in_block, self.gravity, m.dt, m.rebuild_distance, m.overrun_distance,
                    s.tangential_spring, s.wall_spring, s.max_overlap],
            outputs=[*dst, s.rebuild_flag, s.member_rebuild, s.status_flags], device=self.device)
        lanes, group = self.contact_lanes, self.contact_group
        kernel = dem_kernels.dem_substep_kernel(lanes, group, self.contact_max_registers, self.contact_lubrication)
        if lanes > 1 or group > 1:
            wp.launch_tiled(kernel, dim=[-(-m.particle_count // group)], block_dim=lanes * group, **arguments)
        else:
            wp.launch(kernel, dim=m.particle_count, **arguments)

    def issue_block(self, substeps: int | None = None):
        """Issue the launches of one block (used for capture and for eager stepping); `substeps`
        (even) in place of the stepper's own count: a liquid scheme's stage fills its span with them."""
        substeps = self.substeps if substeps is None else substeps
        check = self.model.neighbour_check_interval
        for k in range(substeps):
            if k % check == 0 and k % 2 == 0:
                wp.capture_if(self.state.rebuild_flag, self.rebuild_due_lists)
            self._substep(k, forward=(k % 2 == 0))
        wp.launch(dem_kernels.advance_step_counter, dim=1, device=self.device,
                  inputs=[self.state.step_counter, substeps])
        wp.launch(dem_kernels.flag_runaway_speed, dim=self.model.particle_count, device=self.device,
                  inputs=[self.state.velocity, self.model.particle_member, self.state.member_active,
                          self.speed_limit_table, self.peak_speed], outputs=[self.state.status_flags])

    @property
    def block_time(self) -> float:
        return self.substeps * self.model.dt

    @property
    def dem(self) -> DEMStepper:
        return self

    def state_arrays(self) -> dict:
        """The DEM's share of a checkpoint: the DemState's fields, the pending list rebuild and the
        overlap record since the last snapshot (both carry over), and an ensemble's running switches
        (a stopped member stays stopped)."""
        arrays = {f"dem/{name}": getattr(self.state, name) for name in self.state.CHECKPOINT_FIELDS}
        arrays["dem/rebuild_flag"] = self.state.rebuild_flag
        arrays["dem/member_rebuild"] = self.state.member_rebuild
        arrays["dem/max_overlap"] = self.state.max_overlap
        if self.model.member_count > 1:
            arrays["dem/member_active"] = self.state.member_active
        return arrays

    # -- read-outs (outside the step loop) -----------------------------------------------------

    def status(self) -> dict:
        """Device flags of any member: neighbour overflow, skin overrun, non-finite state, runaway
        speed (host copy)."""
        return self.status_from_flags(self.state.status_flags.numpy())

    def contact_count(self) -> int:
        """Touching pairs now, all members (host copy)."""
        return int(self.enqueue_contact_count().numpy().sum())

    def take_max_overlap(self) -> float:
        """Largest overlap any sphere had since the last call [m]; resets the record."""
        value = float(self.state.max_overlap.numpy().max(initial=0.0))
        self.state.max_overlap.zero_()
        return value

    def time(self) -> float:
        return float(self.state.step_counter.numpy()[0]) * self.model.dt

    def kinetic_energy(self) -> float:
        """Translational plus rotational kinetic energy [J] (host copy)."""
        m = self.model
        v = self.state.velocity.numpy().astype(np.float64)
        w = self.state.angular_velocity.numpy().astype(np.float64)
        return 0.5 * float(np.sum(m.particle_mass_host * np.sum(v * v, axis=1))
                           + np.sum(m.particle_inertia_host * np.sum(w * w, axis=1)))

    # -- read-outs enqueued on the device's stream (Simulation's asynchronous snapshot slots) -------

    @staticmethod
    def status_from_flags(flags: np.ndarray) -> dict:
        """status() from a host copy of DemState.status_flags (one taken on the stream, not now): a
        member's row, or the (M, STATUS_FLAG_COUNT) table (a flag up in any member)."""
        flags = np.asarray(flags).reshape(-1, dem_kernels.STATUS_FLAG_COUNT).max(axis=0)
        return {"neighbour_overflow": bool(flags[dem_kernels.FLAG_NEIGHBOUR_OVERFLOW]),
                "skin_overrun": bool(flags[dem_kernels.FLAG_SKIN_OVERRUN]),
                "nonfinite": bool(flags[dem_kernels.FLAG_NONFINITE]),
                "runaway": bool(flags[dem_kernels.FLAG_RUNAWAY])}

    def enqueue_contact_count(self) -> wp.array:
        """Launch the count of touching pairs into `contact_total` (M,) int32, per member, and return it
        unread: the caller copies it out on the same stream (contact_count() is the synchronous read)."""
        s, m = self.state, self.model
        self.contact_total.zero_()
        wp.launch(dem_kernels.count_contacts, dim=m.particle_count, device=self.device,
                  inputs=[s.position, m.particle_radius, s.neighbour_partner, s.neighbour_count, m.particle_member],
                  outputs=[self.contact_total])
        return self.contact_total

    def enqueue_take_max_overlap(self, host: wp.array):
        """Copy the per-sphere overlap record [m] into `host` (a CPU array of its shape), then reset
        it, both in stream order: the copy holds the record up to now, the next one starts after it.
        Its largest entry (initial 0) is what take_max_overlap() returns."""
        wp.copy(host, self.state.max_overlap)
        self.state.max_overlap.zero_()
