"""The world the vehicle flies in: the structure, its appearance and defects, the scene, the wind."""
