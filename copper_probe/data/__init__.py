"""Episodes in: robot datasets (LeRobot format), perturbations, the simulated world."""
