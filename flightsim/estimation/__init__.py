"""State estimation: the UWB-inertial error-state EKF."""
