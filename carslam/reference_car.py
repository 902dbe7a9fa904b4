"""The reference car's geometry and drive numbers (docs/reference-car.md), written once.

Every settings section that describes the car takes its defaults from here: the simulator's
:class:`carslam.sim.model.CarParams` (the reference car itself), ``[odometry]`` (the geometry
and encoders it dead-reckons with) and ``[explore]`` (the wheelbase, steering limit, throttle
table and body that the planner, the follower and the safety layer assume).  Each component
still reads only its own section, so a car that differs from the reference sets the keys of
each section that uses them.  ``firmware_protocol`` imports nothing from carslam: its built-in
car (``firmware_protocol.source``) keeps its own copy, which a test checks against this one.

Imports nothing, so the config sections that use it stay cheap to load.
"""

from __future__ import annotations

#: wheelbase l of the kinematic bicycle: rear axle to front axle
WHEELBASE_M = 0.26
#: rear track: between the rear wheels' contact points
REAR_TRACK_M = 0.16
#: rolling circumference of a rear wheel
WHEEL_CIRCUMFERENCE_M = 0.204
#: Hall magnets per rear wheel (pulses per revolution)
MAGNETS_PER_WHEEL = 10
#: lidar x_m, y_m, yaw_rad relative to the rear-axle centre
LIDAR_MOUNT = (0.10, 0.0, 0.0)
#: wheel angle at +-100 % steering (the servo's limit), linear in between
MAX_STEERING_DEG = 45.0
#: throttle instruction points and the speed reached at each (thesis Table 6.3, extended
#: linearly to 100 %)
THROTTLE_TABLE_PCT = (0.0, 5.0, 10.0, 15.0, 20.0, 100.0)
THROTTLE_TABLE_M_S = (0.0, 0.0982, 0.233, 0.36, 0.49, 2.45)
#: the body as a box around the rear-axle centre: behind it, ahead of it, half its width
BODY_REAR_M = 0.06
BODY_FRONT_M = 0.34
BODY_HALF_WIDTH_M = 0.095
