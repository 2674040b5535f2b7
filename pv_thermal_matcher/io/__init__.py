"""Bag reading and writing (MCAP), exports and reports; no rclpy."""
