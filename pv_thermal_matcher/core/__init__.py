"""Pure algorithm core: numpy, OpenCV and GTSAM only; never rclpy or ROS message types."""
