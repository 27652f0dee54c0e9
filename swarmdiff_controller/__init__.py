"""swarmdiff_controller."""
