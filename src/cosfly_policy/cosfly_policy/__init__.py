"""CosFly policies: the CosFly-VLA model, baselines, the feasibility clamp and controller.

Everything in this package except the ``*_node`` modules imports without rclpy.
"""
