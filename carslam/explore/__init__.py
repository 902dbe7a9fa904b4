"""Active SLAM: the car explores by itself (docs/explore.md).

``costmap`` (free / unknown / occupied, clearance, frontiers), ``planner`` (hybrid A* for the
kinematic bicycle), ``follower`` (pure pursuit), ``safety`` (the reactive layer), ``explorer``
(the state machine), ``kernels`` (numba, with twins), ``sim`` (the simulator's closed loop),
``demo`` (``carslam demo --explore``), ``scenarios`` (worlds with people), ``config``.
"""
