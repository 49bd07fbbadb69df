"""The liquid stepper's host side at snapshot slots: its read-outs (the mid-plane, the solver's
records, the snapshot values), the checks of a slot's read-out (capped pressure solves, the fluid
step's explicit limits, where a non-finite value sits) and its checkpoint arrays.

`LiquidReadout` is a part of `liquid.LiquidStepper` (its first base class): it reads the stepper's
grid, fluid states, solver, mid-plane buffer and per-sphere records, and launches nothing but the
mid-plane interpolation.
"""

from __future__ import annotations

import math
import sys

import numpy as np
import warp as wp

from warp_tumbler.errors import SimulationError, format_point
from warp_tumbler.kernels import coupling as ck


class LiquidReadout:
    """The read-outs, checks and checkpoint arrays of the Stepper interface (stepper.py) for the
    liquid; mixed into LiquidStepper, whose __init__ sets what they read."""

    # -- liquid read-outs (host, at snapshots) -------------------------------------------------------

    @property
    def fluid(self):
        """The liquid state after a whole block (the ping-pong is back at the first one)."""
        return self.fluid_states[0]

    def midplane_velocity(self) -> np.ndarray:
        """Cell-centred liquid velocity on z = W/2, shape (ny, nx, 3) [m/s] (host copy)."""
        return self.enqueue_midplane_velocity().numpy().copy()

    def enqueue_midplane_velocity(self) -> wp.array:
        """Launch the mid-plane interpolation into `midplane` (ny, nx, 3) [m/s] and return it unread:
        asynchronous snapshots copy it out on the device's stream."""
        u, v, w = self.fluid.velocity.components
        nx, ny, nz = self.grid.shape
        wp.launch(ck.midplane_velocity, dim=(ny, nx), device=self.device,
                  inputs=[u, v, w, *self.midplane_layers], outputs=[self.midplane])
        return self.midplane

    def midplane_origin(self) -> np.ndarray:
        """Position of plane entry [0, 0] [m] (the cell centre of column i = 0, row j = 0, at z = W/2)."""
        g = self.grid
        return np.array([g.origin[0] + 0.5 * g.spacing, g.origin[1] + 0.5 * g.spacing, 0.5 * self.scene.drum_width])

    def grid_momentum(self) -> np.ndarray:
        """Total momentum of the mixture on the grid, sum over faces of rho_face u h^3 [kg m/s] (host;
        for tests: the spheres' momentum is the part of it inside them)."""
        rho = self.fluid.density.numpy().astype(np.float64)
        h3 = self.grid.spacing**3
        total = np.zeros(3)
        for axis, comp in enumerate(self.fluid.velocity.components):
            u = comp.numpy().astype(np.float64)
            pad = [(1, 1) if a == axis else (0, 0) for a in range(3)]
            r = np.pad(rho, pad, mode="edge")
            sl_lo = [slice(None)] * 3
            sl_hi = [slice(None)] * 3
            sl_lo[axis] = slice(0, -1)
            sl_hi[axis] = slice(1, None)
            face_rho = 0.5 * (r[tuple(sl_lo)] + r[tuple(sl_hi)])
            total[axis] = float(np.sum(face_rho * u)) * h3
        return total

    def pressure_stats(self):
        return self.solver.pressure.stats()

    def readout_arrays(self) -> tuple[dict, dict]:
        """Every slot: the sticky stability record (the flags); recorded slots: the mid-plane and the
        pressure solver's scalars and counters (the last solve's statistics). Copied on the stream;
        read with fluid.StabilityReport.from_host / PressureSolveStats.from_host."""
        record = self.solver.record_arrays()
        recorded = ("pressure_scalars", "pressure_counters") + (("viscous_counters",) if self.implicit_viscosity else ())
        return ({"stability_record": record["stability_record"]},
                {"midplane": self.midplane, **{name: record[name] for name in recorded}})

    def enqueue_recorded_readout(self):
        self.enqueue_midplane_velocity()

    def reset_peak_rate(self):
        """Start the record of the smallest limit anew (live step control, once per slot)."""
        self.solver.reset_peak_rate()

    def midplane_geometry(self) -> tuple:
        nx, ny, _ = self.grid.shape
        return ny, nx, self.midplane_origin(), self.grid.spacing

    def snapshot_values(self, readout: dict) -> dict:
        from warp_tumbler.fluid import StabilityReport
        from warp_tumbler.pressure_solver import PressureSolveStats

        stats = PressureSolveStats.from_host(readout["pressure_scalars"], readout["pressure_counters"])
        values = dict(liquid_velocity_midplane=readout["midplane"], pressure_iterations=stats.iterations,
                      pressure_residual=stats.relative_residual, pressure_unconverged_solves=stats.unconverged_solves,
                      fluid_worst_step_ratio=StabilityReport.from_host(readout["stability_record"]).worst_ratio)
        if self.implicit_viscosity:
            sweeps, capped = (int(c) for c in readout["viscous_counters"])
            values.update(viscous_sweeps=sweeps, viscous_capped_solves=capped)
        return values

    @property
    def implicit_viscosity(self) -> bool:
        """The viscous term Crank-Nicolson ([liquid] viscosity_scheme)."""
        return self.solver.implicit_viscosity

    def metadata(self) -> dict:
        g = self.grid
        return {"liquid_density": self.fluid_density, "liquid_viscosity": self.fluid_viscosity,
                "grid_shape": np.asarray(g.shape), "grid_spacing": g.spacing, "grid_origin": np.asarray(g.origin)}


    # -- checks (a slot's read-out) ------------------------------------------------------------------

    def nonfinite_locations(self, readout: dict) -> list[str]:
        from warp_tumbler.fluid import StabilityReport

        report = StabilityReport.from_host(readout["stability_record"])
        return [self._locate_nonfinite_liquid()] if report.nonfinite_checks else []

    def check_limits(self, readout: dict, during: str):
        """Capped pressure solves ([liquid] pressure_unconverged), then the fluid step's explicit
        limits: SimulationError, with the shorter step to go on with where one would do."""
        from warp_tumbler.fluid import FluidStabilityError, StabilityReport
        from warp_tumbler.step_control import LIQUID_STEP_SAFETY

        if "pressure_counters" in readout:
            self._check_pressure_solves(during, readout)
        if "viscous_counters" in readout:
            self._check_viscous_solves(during, readout)
        if not StabilityReport.from_host(readout["stability_record"]).violations:
            return
        try:
            self.solver.raise_if_unstable()
        except FluidStabilityError as e:
            # the sticky worst dt/limit (of the report that tripped) says how much shorter the step had to be
            worst = e.report.worst_ratio
            hint, shorter = "", None
            if math.isfinite(worst) and worst > 1.0:
                # the stepper's step: a live one's is no longer the plan's first
                shorter = LIQUID_STEP_SAFETY * self.fluid_dt / worst
                hint = (f" to {shorter:.3g} s or less ({LIQUID_STEP_SAFETY} of "
                        f"the step the worst check allowed; the flow may grow faster still)")
            raise SimulationError(f"while {during}: {e}; lower [liquid] time_step{hint}",
                                  fluid_time_step=shorter) from None

    def _check_pressure_solves(self, during: str, readout: dict):
        """[liquid] pressure_unconverged: solves that stopped at the iteration cap since the last check
        stop the run or are said on stderr (the counter is sticky on the device; the run file keeps it
        per snapshot)."""
        from warp_tumbler.pressure_solver import PressureSolveStats

        stats = PressureSolveStats.from_host(readout["pressure_scalars"], readout["pressure_counters"])
        new = stats.unconverged_solves - self.unconverged_said
        if new <= 0:
            return
        self.unconverged_said = stats.unconverged_solves
        options = self.solver.model.pressure
        message = (f"{new} pressure solve(s) stopped at [liquid] pressure_max_iterations = "
                   f"{options.max_iterations} above pressure_tolerance = {options.tolerance:g} while "
                   f"{during} ({stats.unconverged_solves} in all; the last ended at a relative residual of "
                   f"{stats.relative_residual:.3g})")
        if self.scene.pressure_unconverged == "stop":
            raise SimulationError(message + "; raise pressure_max_iterations or lower the fluid step "
                                  "([liquid] pressure_unconverged = \"stop\")")
        print("warning: " + message, file=sys.stderr, flush=True)

    def _check_viscous_solves(self, during: str, readout: dict):
        """Crank-Nicolson solves stopped at [liquid] viscous_max_sweeps since the last check: said on
        stderr (the run file keeps the sticky count per snapshot)."""
        capped = int(readout["viscous_counters"][1])
        new = capped - self.viscous_capped_said
        if new <= 0:
            return
        self.viscous_capped_said = capped
        model = self.solver.model
        print(f"warning: {new} Crank-Nicolson viscous solve(s) stopped at [liquid] viscous_max_sweeps = "
              f"{model.viscous_max_sweeps} before viscous_tolerance = {model.viscous_tolerance:g} while {during} "
              f"({capped} in all): raise viscous_max_sweeps or shorten the fluid step", file=sys.stderr, flush=True)

    def _locate_nonfinite_liquid(self) -> str:
        grid = self.grid
        h, origin = grid.spacing, np.asarray(grid.origin)
        for state in self.fluid_states:
            fields = {f"velocity_{a}": c for a, c in zip("xyz", state.velocity.components)}
            fields.update(density=state.density, viscosity=state.viscosity, pressure=state.pressure)
            for name, array in fields.items():
                values = array.numpy()
                bad = np.argwhere(~np.isfinite(values))
                if bad.size:
                    index = bad[0]
                    # a face sits on the lower cell boundary along its own axis, at centres along the others
                    offset = np.full(3, 0.5)
                    if name.startswith("velocity"):
                        offset["xyz".index(name[-1])] = 0.0
                    where = origin + h * (index + offset)
                    kind = "face" if name.startswith("velocity") else "cell"
                    return (f"{len(bad)} value(s) of liquid {name}, the first at {kind} "
                            f"{tuple(int(c) for c in index)}, at {format_point(where)} m")
        return "the liquid (flagged by a step, not in the current fields)"

    def checkpoint_arrays(self) -> dict:
        """The DEM's share and, under "liquid/", the liquid's (docs/FORMAT.md)."""
        return {**self.dem.state_arrays(), **{f"liquid/{name}": a for name, a in self.liquid_arrays().items()}}

    def liquid_arrays(self) -> dict:
        """name -> device array of the liquid's share of a checkpoint: the fluid state after a whole
        block (the other ping-pong state is rebuilt from it within the next step), the solver's
        carried records, and any per-sphere record kept across steps."""
        fluid = self.fluid
        arrays = {f"velocity_{axis}": c for axis, c in zip("xyz", fluid.velocity.components)}
        for name in ("pressure", "pressure_increment", "density", "viscosity", "has_tendency"):
            arrays[name] = getattr(fluid, name)
        if fluid.tendency is not None:
            arrays.update({f"tendency_{axis}": c for axis, c in zip("xyz", fluid.tendency.components)})
        arrays.update(self.solver.record_arrays())
        for name in ("forcing_impulse", "forcing_angular_impulse", "inner_momentum"):
            if getattr(self, name, None) is not None:
                arrays[name] = getattr(self, name)
        return arrays

    def hydrodynamic_impulse(self) -> tuple[np.ndarray, np.ndarray]:
        """(impulse [N s], angular impulse about the centre [N m s]) the liquid gave each sphere since
        the liquid was reset, shape (N, 3) each, float64 (host): minus what the spheres' forcing gave
        the grid, all parts. For a sphere at constant velocity (prescribed) the momentum inside it
        does not change, so this over a time interval is the mean hydrodynamic force on it (seed, with
        gravity: it also holds the sphere's weight; direct forcing: the liquid's force alone, with
        the change of the liquid's momentum inside). Needs record_forcing."""
        return (-self.forcing_impulse.numpy().sum(axis=1).astype(np.float64),
                -self.forcing_angular_impulse.numpy().sum(axis=1).astype(np.float64))


