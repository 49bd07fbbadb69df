"""Rerun entity paths of a warp-tumbler recording (the list in docs/VIEWER.md), in one place.

Spatial entities are in the drum frame of docs/FORMAT.md: metres, drum axis along z through the
origin. The mid-plane entities are in the slice's pixel space (one pixel per liquid cell, +y up).
"""

WORLD = "/world"
SPHERES = "/world/spheres"  # Points3D: centres, true radii, colour = speed
DRUM_OUTLINE = "/world/drum/outline"  # static LineStrips3D: the two end circles and the axis
DRUM_MARK = "/world/drum/mark"  # LineStrips3D: a radius on each end plate at the drum angle
SPHERE_SCALE_BAR = "/world/speed_scale/bar"  # static LineStrips3D: the sphere colour scale
SPHERE_SCALE_LABELS = "/world/speed_scale/labels"  # Points3D labels: the scale's ends [m/s]

MIDPLANE = "/midplane"
LIQUID_SPEED = "/midplane/liquid_speed"  # Image (ny, nx) RGB: |u| on the mid-plane
LIQUID_ARROWS = "/midplane/liquid_velocity"  # Arrows2D: in-plane (u_x, u_y) on a thinned grid
MIDPLANE_DRUM = "/midplane/drum"  # static LineStrips2D: the drum wall in the slice
LIQUID_SCALE_BAR = "/midplane/speed_scale/bar"  # Image: the liquid colour scale, right of the slice
LIQUID_SCALE_LABELS = "/midplane/speed_scale/labels"  # Points2D labels: the scale's ends [m/s]

PLOTS = "/plots"
BED_ANGLE = "/plots/bed_angle"  # [°]
KINETIC_ENERGY = "/plots/kinetic_energy"  # children translational, rotational, total [J]
CONTACTS = "/plots/contacts"  # sphere–sphere contacts
MAX_OVERLAP = "/plots/max_overlap"  # [% of the mean diameter]
STEP_SIZE = "/plots/step_size"  # DEM step [s]
SIM_RATE = "/plots/sim_rate"  # simulated seconds per wall-clock second between logged snapshots
PRESSURE_ITERATIONS = "/plots/pressure/iterations"  # liquid runs only
PRESSURE_RESIDUAL = "/plots/pressure/residual"  # liquid runs only
