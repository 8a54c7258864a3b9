"""The robot: one Protocol (``control.robot.protocol.Robot``) and its backends.

The twin (``sim/ur.py``) and the real UR5e backend on ur_rtde (``control/robot/ur.py``,
docs/ur-backend.md) both satisfy the same Protocol, so the controller cannot tell them apart.
"""
