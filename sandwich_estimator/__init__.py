"""sandwich_estimator: state estimation for backlash sandwich systems (Li, Tan, Dong, Li 2016).

The numerical core (``model``, ``filters``, ``plant``, ``bags``) imports without rclpy;
the ROS 2 nodes live in ``sandwich_estimator.ros``.
"""

__version__ = '0.1.0'
