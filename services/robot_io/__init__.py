"""robot_io: the robot and its cameras on the bus, and the last line of safety.

Backends: ``sim`` (MuJoCo digital twin, :mod:`services.robot_io.sim`) and ``iiwa`` (the real
KUKA LBR iiwa 14 through a bridge; imported lazily).
"""
