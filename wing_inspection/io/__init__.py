"""I/O layer: bags (rosbags) and message <-> numpy conversion. No rclpy import at module level."""
