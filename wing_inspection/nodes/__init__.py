"""One thin rclpy node per module; each converts messages, calls core and publishes the result."""
