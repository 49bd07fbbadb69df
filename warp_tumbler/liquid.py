"""The liquid-immersed tumbler: DEM, liquid solver and immersed boundary, one fluid step at a time.

[liquid] coupling = "direct" (the default; docs/METHOD.md sec. 4, docs/COUPLING.md), step n -> n+1:

    P1  DEM substeps filling dt: contact forces only
    P2  alpha from the new positions (the liquid's density stays rho_f everywhere)
    F1  momentum predictor u~
    P2+B on u~: the drum's body (faces wholly outside the cylinder) reset to Omega x r, then
        marker_forcing_passes passes over every marker, spheres' and cylinder's
    F2  projection (pressure solve)
    P3  each sphere's Newton-Euler step: its markers' reaction, the change of the liquid's momentum
        inside it and its buoyant weight, on top of the motion after its contacts

coupling = "seed", the seed's hybrid forcing:

    P1  DEM substeps (contact forces only; gravity, buoyancy and drag come through P3's fit)
    P2  alpha, rho^{n+1}, mu^{n+1} (the spheres a dense fluid on the grid); u^n forced to the
        spheres' velocity: volume part on the solid share of every face, marker part on the fluid
        share (the straddling-cell rule), the markers' reaction summed over the passes
    F1  momentum predictor u~
    B   the drum: its body blended towards Omega x r by its share outside the cylinder, and the
        cylinder's markers, on u~
    F2  projection
    P3  rigid fit of the momentum inside each sphere, less its markers' reaction; the interior is
        blended to that rigid motion

Near contacts ([liquid] exclusion_gap_cells, hydrodynamics_in_contact; off by default): sphere
markers closer than the gap to a wall or a partner spread nothing (seed: nor the cut faces there),
and a touching sphere keeps its motion after the contacts plus its buoyant weight. Body retraction
([liquid] body_retraction, seed only): the forcing sees a ball of r - delta (docs/COUPLING.md).

A block is two fluid steps (the liquid states ping-pong a -> b -> a), captured once as a graph. The read-outs at
snapshot slots, their checks and the checkpoint arrays are liquid_readout.py's (`LiquidReadout`).

Prescribed ("kinematic") spheres, [particles] prescribed_velocity: the DEM sees them infinitely heavy
(contacts do not move them; they must not touch a wall or each other), P3 keeps their given motion,
and the forcing's impulse on the liquid is recorded per sphere (`forcing_impulse`): minus it over a
time is the liquid's force on the sphere (drag, tests/test_drag.py, benchmarks/bench_drag.py).
"""

from __future__ import annotations

import math
from fractions import Fraction

import numpy as np
import warp as wp

from warp_tumbler.fluid import STAGES, FluidSolver
from warp_tumbler.fluid_grid import FaceField
from warp_tumbler.kernels import coupling as ck
from warp_tumbler.liquid_readout import LiquidReadout
from warp_tumbler.immersed_boundary import ImmersedBoundary
from warp_tumbler.dem_model import DemModel, DemState
from warp_tumbler.scene import LiquidScene
from warp_tumbler.stepper import DEMStepper, Stepper

FLUID_STEPS_PER_BLOCK = 2  # the two liquid states ping-pong


class LiquidStepper(LiquidReadout, Stepper):
    """Advances spheres and liquid together by blocks of two fluid steps (see the module doc).

    The Stepper interface (stepper.py) with the liquid's read-outs, checkpoint arrays, snapshot
    fields and checks.
    """

    unstable_step_advice = ", or lower [liquid] time_step"

    def __init__(self, liquid: LiquidScene, model: DemModel, state: DemState, *, fluid_dt: float,
                 substeps_per_fluid_step: int, use_graph: bool = True, record_forcing: bool | None = None):
        """liquid: the scene's liquid half (scene.build_liquid_scene). record_forcing: keep the
        per-sphere forcing impulse (one more moment pass per step); default on when spheres are
        prescribed."""
        self.scene = liquid
        self.model = model
        self.state = state
        self.device = model.device
        self.fluid_dt = float(fluid_dt)
        self.substeps_per_fluid_step = substeps_per_fluid_step
        self.use_graph = use_graph
        self._graphs = {}  # fluid step [DEM substeps] -> its block's graph, the present one's excepted
        self.stage_span = 1.0  # the share of fluid_dt the stage being recorded advances
        self._init_dem(liquid, record_forcing=record_forcing)
        self._init_fluid(liquid)
        self._init_forcing_arrays()
        self._init_midplane()
        # the first fluid step needs rho^n of the initial fill
        self._initial_fields()

    def _init_dem(self, liquid: LiquidScene, *, record_forcing: bool | None):
        """The prescribed spheres' start, whether the forcing impulse is kept, and the DEM of P1."""
        model, state = self.model, self.state
        self.prescribed, self.prescribed_velocity = liquid.prescribed, liquid.prescribed_velocity
        self.prescribed_count = liquid.prescribed_count
        self.unconverged_said = 0  # capped pressure solves already said (check_limits)
        self.viscous_capped_said = 0  # capped Crank-Nicolson solves already said
        self.prescribed_angular_velocity = wp.zeros(model.particle_count, dtype=wp.vec3, device=self.device)
        self._start_prescribed()
        self.record_forcing = self.prescribed_count > 0 if record_forcing is None else bool(record_forcing)
        # P1: the DEM adds contact forces only; gravity acts on the mixture in the liquid solve
        self.dem = DEMStepper(liquid.contact_model, state, substeps=self.substeps_per_fluid_step, use_graph=False,
                              gravity=(0.0, 0.0, 0.0))

    def _init_fluid(self, liquid: LiquidScene):
        """The liquid solver and its two states, the immersed boundary and the forcing's shares and
        markers (spheres' and drum's) of the scene."""
        model = self.model
        self.grid = liquid.grid
        self.fluid_density = liquid.fluid_density
        self.fluid_viscosity = liquid.fluid_viscosity
        self.particle_density = liquid.particle_density
        self.direct = liquid.direct
        self.mixture_particle_density = liquid.mixture_particle_density
        self.solver = FluidSolver(liquid.fluid, device=self.device)
        self.fluid_states = [self.solver.state(density=self.fluid_density, viscosity=self.fluid_viscosity)
                             for _ in range(2)]
        radius = model.particle_radius.numpy().astype(np.float64)
        self.ib = ImmersedBoundary(self.grid, sphere_count=model.particle_count,
                                   max_radius=float(radius.max()) if radius.size else 0.0,
                                   options=liquid.coupling, device=self.device)
        self.forcing_radius = liquid.forcing_radius
        self.forced_mass_share, self.forced_inertia_share = liquid.forced_mass_share, liquid.forced_inertia_share
        self._set_buoyant_gravity_step()
        self.sphere_markers = liquid.sphere_markers
        self.marker_passes = liquid.marker_passes
        self._init_near_contact()
        self.drum_forced = liquid.drum_forced
        self.drum_markers = liquid.drum_markers
        self.drum_fraction, self.drum_body_share = liquid.drum_fraction, liquid.drum_body_share

    def _init_forcing_arrays(self):
        """The forcing's face fields and the per-sphere records it keeps."""
        model = self.model
        self.force = FaceField.zeros(self.grid, device=self.device)
        self.fluid_share = FaceField.zeros(self.grid, device=self.device)
        if self.direct:  # the markers drive every face they reach, so all of a spread lands
            for share in self.fluid_share.components:
                share.fill_(1.0)
        self.reaction_force = wp.zeros(model.particle_count, dtype=wp.vec3, device=self.device)
        self.reaction_torque = wp.zeros(model.particle_count, dtype=wp.vec3, device=self.device)
        self.forcing_impulse = wp.zeros((model.particle_count, ck.FORCING_PARTS), dtype=wp.vec3d, device=self.device)
        """Per sphere and part (ck.FORCING_*), the impulse its forcing gave the grid since the liquid
        was reset [N s], float64; only kept with record_forcing."""
        self.forcing_angular_impulse = wp.zeros((model.particle_count, ck.FORCING_PARTS), dtype=wp.vec3d,
                                                device=self.device)
        """The same for the angular impulse about the sphere's centre [N m s]."""
        self.inner_momentum = (wp.zeros((model.particle_count, 2), dtype=wp.vec3d, device=self.device)
                               if self.direct else None)
        """Direct forcing: the liquid's momentum [kg m/s] and angular momentum about the centre
        [kg m^2/s] inside each sphere after the last step, float64 (N, 2)."""

    def _init_midplane(self):
        """The mid-plane read-out's buffer and the layers it interpolates."""
        nx, ny, nz = self.grid.shape
        self.midplane = wp.zeros((ny, nx, 3), dtype=wp.float32, device=self.device)
        # the plane z = W/2: through cell centres if nz is odd, else between layers nz/2 - 1 and nz/2
        self.midplane_layers = ((nz - 1) // 2, nz // 2)

    # -- prescribed spheres ---------------------------------------------------------------------------

    def _start_prescribed(self):
        """Kinematic spheres ([particles] prescribed_velocity) start at their given motion."""
        if not self.prescribed_count:
            return
        held = self.prescribed.numpy().astype(bool)[:, None]
        target = self.prescribed_velocity.numpy()
        for name, value in (("velocity", target), ("angular_velocity", np.zeros_like(target))):
            for array in (getattr(self.state, name), getattr(self.state, f"{name}_alt")):
                array.assign(np.where(held, value, array.numpy()).astype(np.float32))

    def _init_near_contact(self):
        """[liquid] exclusion_gap_cells, exclusion_volume, hydrodynamics_in_contact (config.py): the
        sphere forcing left out near walls and partners, and the liquid's force left out while
        touching (docs/VALIDATION.md, the Gondret bounces). Off by default: nothing is launched."""
        liquid, s = self.scene, self.state
        self.exclusion_gap = liquid.exclusion_gap
        self.dry_contacts = liquid.dry_contacts
        if self.exclusion_gap > 0.0 or self.dry_contacts:
            self.ib.set_near_surface_exclusion(
                gap=self.exclusion_gap, volume=liquid.exclusion_volume and not self.direct,
                drum_radius=liquid.drum_radius, drum_width=liquid.drum_width, position=s.position,
                radius=self.model.particle_radius, neighbour_partner=s.neighbour_partner,
                neighbour_count=s.neighbour_count)
        if self.dry_contacts:
            n = self.model.particle_count
            self.velocity_after_contacts = wp.zeros(n, dtype=wp.vec3, device=self.device)
            self.angular_velocity_after_contacts = wp.zeros(n, dtype=wp.vec3, device=self.device)

    def _set_buoyant_gravity_step(self):
        self.buoyant_gravity_step = self.scene.buoyant_gravity_step(self.fluid_dt)

    # -- pieces -----------------------------------------------------------------------------------

    def _mixture_into(self, fluid_state, *, fields: bool = True):
        """alpha of the spheres where they are now and, with `fields`, rho and mu of the mixture into
        fluid_state (with direct forcing they are rho_f and mu_f everywhere: set once, at the start)."""
        self.ib.compute_solid_fraction(position=self.state.position, radius=self.forcing_radius)
        if not self.direct:  # the seed's markers drive only what neither a sphere nor the drum's body holds
            for extra, fraction in zip(self.drum_fraction.components, self.ib.solid_fraction.components):
                wp.launch(ck.add_fraction, dim=fraction.shape, inputs=[extra], outputs=[fraction], device=self.device)
        if not fields:
            return
        self.ib.compute_mixture_fields(fluid_density=self.fluid_density, particle_density=self.mixture_particle_density,
                                       fluid_viscosity=self.fluid_viscosity, density_out=fluid_state.density,
                                       viscosity_out=fluid_state.viscosity)

    def _initial_fields(self):
        hydrostatic = self.hydrostatic_pressure()
        for fluid_state in self.fluid_states:
            fluid_state.pressure.assign(hydrostatic)
            self._mixture_into(fluid_state)

    def hydrostatic_pressure(self) -> np.ndarray:
        """p = rho_f g . x, mean removed [Pa] (host, set-up only): the liquid at rest starts in
        balance. From p = 0 the first predictor gives the whole liquid g dt, the drum's forcing cuts
        that off at the wall, and the projection cannot remove the shear left (measured: 2.7 mm/s of
        spurious flow, tests/test_hard_cases.py)."""
        x, y, z = self.grid.cell_centres()
        g = self.solver.model.gravity
        p = self.fluid_density * (g[0] * x + g[1] * y + g[2] * z)
        return (p - p.mean()).astype(np.float32)

    def reset_liquid(self):
        """Liquid at rest around the spheres where they are now (after the fill has settled)."""
        for fluid_state in self.fluid_states:
            for c in fluid_state.velocity.components:
                c.zero_()
            fluid_state.pressure_increment.zero_()
            fluid_state.has_tendency.zero_()
        self.forcing_impulse.zero_()
        self.forcing_angular_impulse.zero_()
        if self.inner_momentum is not None:  # the liquid inside is at rest too
            self.inner_momentum.zero_()
        self._initial_fields()

    def _zero_force(self):
        for c in self.force.components:
            c.zero_()

    def _fluid_step(self, current, following):
        """One fluid step current -> following: each of the scheme's stages in the order of the
        module doc (RK3's three run current -> following -> current -> following)."""
        stages = self.solver.stages
        for index, stage in enumerate(stages):  # an odd count of stages ends in `following`
            self._stage(current, following, stage, check=index == 0, last=index == len(stages) - 1)
            current, following = following, current

    def _stage(self, current, following, stage, *, check: bool, last: bool = True):
        """One stage (the whole step for Euler and AB2): P1 over span dt, P2, F1 with the stage's
        weights, the forcing, F2 over span dt, P3."""
        dt = self.fluid_dt
        self.stage_span = stage.span
        self.dem.issue_block(substeps=round(stage.span * self.substeps_per_fluid_step))  # P1
        self._drive_walls()
        self._mixture_into(following, fields=not self.direct)  # P2: alpha, rho^{n+1}, mu^{n+1}
        if not self.direct:
            self.force_to_spheres(current)  # seed P2: u^n to the spheres' velocity after their contacts
        # The faces a forcing resets to rigid motion every step are left out of the advection
        # limit: seed, alpha^{n+1} of spheres and drum body (P2 above: u^n was just forced there;
        # with [liquid] exclusion_volume the cut faces near a contact are not forced, yet weighted
        # as if they were); direct, only the drum's body. Checked once per step, from u^n.
        if check:
            forced = self.drum_body_share if self.direct else self.ib.solid_fraction
            self.solver.check_stability(state=current, dt=dt, forced_fraction=forced)
        self.solver.advance_momentum(state_in=current, state_out=following, dt=dt, stage=stage)  # F1: u~
        if self.direct:
            self.force_to_surfaces(following)  # P2 and B on u~
        else:
            self.force_to_drum(following)  # B, on u~
        self.solver.viscous_correction(state_in=current, state_out=following, dt=dt, stage=stage)  # F1': Crank-Nicolson
        self.solver.project(state_in=current, state_out=following, dt=stage.span * dt, last_stage=last)  # F2
        if self.direct:
            self.move_spheres(following)  # P3: Newton-Euler
        else:
            self.rigidify(following)  # P3: the seed's fit

    def _drive_walls(self):
        """The end plates' angular velocity at the stage's start, from the drum's drive and clock."""
        s = self.state
        wp.launch(ck.drum_speed_to_walls, dim=1, device=self.device,
                  inputs=[s.drum_drive, s.step_counter, self.model.dt], outputs=[self.solver.wall_angular_velocity])

    @property
    def stage_buoyant_gravity_step(self) -> wp.vec3:
        """The sphere's weight less buoyancy over the present stage's span of dt, per unit mass [m/s]."""
        return wp.vec3(*(self.stage_span * g for g in self.buoyant_gravity_step))

    def _apply(self, fluid_state):
        self.ib.apply_force(velocity=fluid_state.velocity, force=self.force, density=fluid_state.density,
                            dt=self.fluid_dt)

    def _volume_force(self, fluid_state, velocity, angular_velocity):
        """Drive the solid share of every face inside a sphere to the given rigid motion."""
        self._zero_force()
        self.ib.add_volume_force(velocity=fluid_state.velocity, density=fluid_state.density,
                                 position=self.state.position, radius=self.forcing_radius,
                                 sphere_velocity=velocity, sphere_angular_velocity=angular_velocity,
                                 dt=self.fluid_dt, force=self.force)
        self._apply(fluid_state)

    def _marker_force(self, fluid_state, markers):
        """One marker pass: drive the fluid share of the faces around `markers` to their target
        velocity, from the field as it is now (a later pass sees what the earlier ones left)."""
        ib = self.ib
        ib.interpolate(velocity=fluid_state.velocity, markers=markers, wall_omega=self.solver.wall_angular_velocity)
        ib.compute_marker_force(markers=markers, density=self.fluid_density, dt=self.fluid_dt)
        self._spread_marker_force(fluid_state, markers)

    def _spread_marker_force(self, fluid_state, markers):
        """Spread markers.force (seed: onto the faces' fluid share) and apply it to the field."""
        if markers is self.sphere_markers:
            self.ib.exclude_near_surface_markers(markers=markers)  # none unless [liquid] exclusion_gap_cells
        self._zero_force()
        # seed: onto the share of each face that neither a sphere nor the drum's body holds
        self.ib.spread(markers=markers, force=self.force, fluid_only=not self.direct)
        self._apply(fluid_state)

    def force_to_surfaces(self, fluid_state):
        """Direct forcing, P2 and B together on u~: the drum's body (wholly outside faces) to its
        rigid motion, then every marker (spheres' and cylinder's) to its target, in
        marker_forcing_passes passes of all markers (multi-direct forcing, Luo et al. 2007; Breugem
        2012), each pass interpolating what the previous ones left."""
        s = self.state
        if self.dry_contacts:  # the motion after P1's contacts, kept in P3 by spheres that touch
            wp.copy(self.velocity_after_contacts, s.velocity)
            wp.copy(self.angular_velocity_after_contacts, s.angular_velocity)
        sets = []
        if self.drum_forced:
            self._drive_drum_body(fluid_state)
            self.ib.update_markers(markers=self.drum_markers, wall_omega=self.solver.wall_angular_velocity)
            sets.append(self.drum_markers)
        if self.sphere_markers is not None:
            self.ib.update_markers(markers=self.sphere_markers, position=s.position, velocity=s.velocity,
                                   angular_velocity=s.angular_velocity)
            self._begin_marker_reaction()
            sets.append(self.sphere_markers)
        for _ in range(self.marker_passes):
            for markers in sets:
                self._marker_force(fluid_state, markers)
                if markers is self.sphere_markers:
                    self._add_marker_reaction()

    def force_to_spheres(self, fluid_state):
        """P2 (seed): u^n inside and around every sphere to the sphere's rigid motion after its
        contacts; records what the markers gave the liquid (the spheres take it back in rigidify)."""
        if self.sphere_markers is None:
            return
        s = self.state
        if self.dry_contacts:  # the motion after P1's contacts, kept in P3 by spheres that touch
            wp.copy(self.velocity_after_contacts, s.velocity)
            wp.copy(self.angular_velocity_after_contacts, s.angular_velocity)
        if self.record_forcing:  # what the volume part below gives the grid, from the moments of u^n
            self.ib.accumulate_moments(velocity=fluid_state.velocity, density=fluid_state.density,
                                       position=s.position, radius=self.forcing_radius)
            self._record_forcing(ck.FORCING_BEFORE)
        self._volume_force(fluid_state, s.velocity, s.angular_velocity)
        self.ib.update_markers(markers=self.sphere_markers, position=s.position, velocity=s.velocity,
                               angular_velocity=s.angular_velocity)
        self._sphere_marker_passes(fluid_state)

    def _sphere_marker_passes(self, fluid_state):
        """The sphere markers' part of P2, their markers placed: multi-direct forcing ([liquid]
        marker_forcing_passes, Luo et al. 2007), each pass interpolating the field the previous one
        left, the reaction summed over the passes."""
        self._begin_marker_reaction()
        for _ in range(self.marker_passes):
            self._marker_force(fluid_state, self.sphere_markers)
            self._add_marker_reaction()

    def move_spheres(self, fluid_state):
        """P3 with direct forcing: each sphere's Newton-Euler step from its markers' reaction and the
        change of the liquid's momentum inside it (kernels/coupling.py sphere_motion_direct_forcing);
        a prescribed sphere keeps its given motion."""
        if self.sphere_markers is None:
            return
        s, ib = self.state, self.ib
        ib.accumulate_moments(velocity=fluid_state.velocity, density=fluid_state.density, position=s.position,
                              radius=self.forcing_radius)
        wp.launch(ck.sphere_motion_direct_forcing, dim=self.model.particle_count, device=self.device,
                  inputs=[self.prescribed, self.prescribed_velocity, self.prescribed_angular_velocity, ib.moments,
                          self.reaction_force, self.reaction_torque, self.model.particle_inv_mass,
                          self.model.particle_inv_inertia, self.fluid_dt, self.stage_buoyant_gravity_step,
                          int(self.record_forcing)],
                  outputs=[self.inner_momentum, s.velocity, s.angular_velocity, self.forcing_impulse,
                           self.forcing_angular_impulse])
        if self.dry_contacts:
            ib.keep_motion_in_contact(prescribed=self.prescribed, buoyant_gravity_step=self.stage_buoyant_gravity_step,
                                      velocity_after_contacts=self.velocity_after_contacts,
                                      angular_velocity_after_contacts=self.angular_velocity_after_contacts,
                                      velocity=s.velocity, angular_velocity=s.angular_velocity)

    def rigidify(self, fluid_state):
        """P3: each sphere moves with the rigid motion of the momentum inside it (less its markers'
        reaction), a prescribed one with its given motion, and its interior is blended to that
        motion."""
        if self.sphere_markers is None:
            return
        s, ib = self.state, self.ib
        ib.fit_rigid_motion(velocity=fluid_state.velocity, density=fluid_state.density, position=s.position,
                            radius=self.forcing_radius,
                            reaction=(self.reaction_force, self.reaction_torque, self.fluid_dt))
        wp.launch(ck.sphere_motion_after_fit, dim=self.model.particle_count, device=self.device,
                  inputs=[self.prescribed, self.prescribed_velocity, self.prescribed_angular_velocity,
                          ib.rigid_velocity, ib.rigid_angular_velocity, self.forced_mass_share,
                          self.forced_inertia_share, wp.vec3(*self.buoyant_gravity_step)],
                  outputs=[s.velocity, s.angular_velocity])
        if self.dry_contacts:
            ib.keep_motion_in_contact(prescribed=self.prescribed, buoyant_gravity_step=self.buoyant_gravity_step,
                                      velocity_after_contacts=self.velocity_after_contacts,
                                      angular_velocity_after_contacts=self.angular_velocity_after_contacts,
                                      velocity=s.velocity, angular_velocity=s.angular_velocity)
        if self.record_forcing:  # the blend below and the markers' push (the fit took their reaction out)
            self._record_forcing(ck.FORCING_AFTER)
        self._volume_force(fluid_state, s.velocity, s.angular_velocity)

    def _record_forcing(self, part: int):
        """Add what a volume pass to the spheres' present motion gives the grid, from ib.moments."""
        wp.launch(ck.add_forcing_impulse, dim=self.model.particle_count, device=self.device,
                  inputs=[part, self.ib.moments, self.state.velocity, self.state.angular_velocity],
                  outputs=[self.forcing_impulse, self.forcing_angular_impulse])

    def force_to_drum(self, fluid_state):
        """B (seed): the drum's body outside the cylinder turns rigidly (volume part), and the
        cylinder's markers drive the liquid's share of the faces they straddle to Omega x r (marker
        part)."""
        if not self.drum_forced:
            return
        self._drive_drum_body(fluid_state)
        self.ib.update_markers(markers=self.drum_markers, wall_omega=self.solver.wall_angular_velocity)
        self._marker_force(fluid_state, self.drum_markers)

    def _drive_drum_body(self, fluid_state):
        for axis, (fraction, u) in enumerate(zip(self.drum_body_share.components, fluid_state.velocity.components)):
            wp.launch(ck.drive_drum_body, dim=fraction.shape, device=self.device,
                      inputs=[axis, self.ib._grid, fraction, self.solver.wall_angular_velocity], outputs=[u])

    def _begin_marker_reaction(self):
        """Zero the spheres' marker reaction and take the faces' fluid share 1 - alpha for this step
        (seed; with direct forcing every face is the markers', the share is 1)."""
        if not self.direct:
            for solid, share in zip(self.ib.solid_fraction.components, self.fluid_share.components):
                wp.launch(ck.fluid_fraction, dim=solid.shape, inputs=[solid], outputs=[share], device=self.device)
        self.reaction_force.zero_()
        self.reaction_torque.zero_()

    def _add_marker_reaction(self):
        """Add the force and torque each sphere's markers delivered in the pass just made: F_m dV_m
        times the spread's landed share, the delta-weighted (1 - alpha) at the marker (interpolating
        the share with the same wall folding as the spread, so the sum is exactly what the faces
        received). Overwrites markers.velocity (the next pass interpolates the field again)."""
        ib, markers = self.ib, self.sphere_markers
        ib.interpolate(velocity=self.fluid_share, markers=markers)  # walls at rest: ghosts mirror the share
        wp.launch(ck.marker_reaction_per_body, dim=markers.count, device=self.device,
                  inputs=[markers.body, markers.offset, markers.force, markers.weight, markers.velocity],
                  outputs=[self.reaction_force, self.reaction_torque])

    def issue_block(self):
        a, b = self.fluid_states
        self._fluid_step(a, b)
        self._fluid_step(b, a)

    def set_fluid_substeps(self, substeps: int):
        """Make the fluid step `substeps` DEM substeps (a multiple of substep_multiple): the blocks
        launched next are that step's, each step's graph captured once and kept."""
        if substeps == self.substeps_per_fluid_step:
            return
        if self.graph is not None:
            self._graphs[self.substeps_per_fluid_step] = self.graph
        self.substeps_per_fluid_step = substeps
        self.fluid_dt = substeps * self.model.dt
        self._set_buoyant_gravity_step()
        self.graph = self._graphs.get(substeps)

    def advance_blocks(self, blocks: list[tuple[int, int]]):
        """Advance by (fluid step [DEM substeps], blocks) in turn (live step control); launches only."""
        for substeps, count in blocks:
            self.set_fluid_substeps(substeps)
            self.advance(count)

    # -- the rest of the DEMStepper interface Simulation uses ---------------------------------------

    @property
    def block_time(self) -> float:
        return FLUID_STEPS_PER_BLOCK * self.fluid_dt

    def status(self) -> dict:
        return self.dem.status()

    def contact_count(self) -> int:
        return self.dem.contact_count()

    def take_max_overlap(self) -> float:
        return self.dem.take_max_overlap()

    def time(self) -> float:
        return self.dem.time()

    def kinetic_energy(self) -> float:
        return self.dem.kinetic_energy()

    def start_run(self):
        self.reset_liquid()  # liquid at rest around the settled bed

    def restored(self, *, retimed: bool):
        if retimed:  # an AB2 history belongs to the old step: the first step is forward Euler
            self.fluid.has_tendency.zero_()
        self.unconverged_said = self.pressure_stats().unconverged_solves  # counted (and said) by the earlier run
        self.viscous_capped_said = int(self.solver.viscous_counters.numpy()[1])


def substep_multiple(time_scheme: str) -> int:
    """The DEM substeps of a fluid step come in multiples of this: every stage's span of them an even
    count (the DEM's ping-pong buffers); 2 for one-stage schemes, 30 for RK3 (spans 8/15, 2/15, 1/3)."""
    multiple = 2
    for stage in STAGES[time_scheme]:
        span = Fraction(stage.span).limit_denominator(1000)
        multiple = math.lcm(multiple, 2 * span.denominator // math.gcd(2, span.numerator))
    return multiple


def liquid_substeps(dem_dt_max: float, fluid_dt: float, time_scheme: str = "euler") -> int:
    """DEM substeps filling one fluid step with a step no larger than dem_dt_max, a multiple of
    substep_multiple(time_scheme)."""
    multiple = substep_multiple(time_scheme)
    n = math.ceil(fluid_dt / dem_dt_max - 1e-9)
    return multiple * math.ceil(n / multiple)
