"""CosFly evaluation: crash-safe bag recording and the paper's metrics computed from bags.

Everything in this package except the ``*_node`` modules imports without rclpy.
"""
