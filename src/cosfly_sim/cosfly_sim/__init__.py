"""CosFly simulator: a PyBullet city, pedestrians, a 4-DoF UAV and its camera.

Everything in this package except the ``*_node`` modules imports without rclpy.
"""
