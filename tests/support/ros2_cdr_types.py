"""Extra ROS 2 message types for the CDR vectors of tests/test_ros2_vectors.py (pycdr2 structs, at module level
and without postponed annotations: pycdr2 resolves field types by name in the defining module)."""

from dataclasses import dataclass

from pycdr2 import IdlStruct
from pycdr2.types import array, float64

from pi2_dist.robot.ros2_msgs import Header


@dataclass
class Vector3(IdlStruct, typename="geometry_msgs/msg/Vector3"):
    x: float64
    y: float64
    z: float64


@dataclass
class MagneticField(IdlStruct, typename="sensor_msgs/msg/MagneticField"):
    header: Header
    magnetic_field: Vector3
    magnetic_field_covariance: array[float64, 9]
