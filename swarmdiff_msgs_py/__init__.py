"""swarmdiff_msgs_py."""
