"""Objects in space, beyond the paper: detections lifted to 3D with the odometry's points, merged into instances."""
