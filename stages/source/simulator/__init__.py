"""Kinect v2 simulator: gait generator, scene, body, renderer and sensor model (issue 3, part 1)."""
