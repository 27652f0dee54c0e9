"""swarmdiff_planner."""
