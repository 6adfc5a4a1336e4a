"""Sensors on the vehicle: IMU, UWB ranging, barometer and camera."""
