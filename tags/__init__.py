"""AprilTag and QR detection, tag pose, surveyed tag map, error model, visual servo and alignment gate."""
