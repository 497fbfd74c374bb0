"""scanguide: constrained-optimization virtual fixtures for robot-guided ultrasound."""
