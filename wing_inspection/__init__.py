"""wing_inspection: drone images of an aircraft -> measured 3D surface and damage report.

Layout: ``core/`` (algorithms, never imports ROS), ``io/`` (bags, message <-> numpy),
``nodes/`` (one thin rclpy node per module), ``sim/`` (the simulator), ``cli.py``.
"""

__version__ = "0.1.0"
