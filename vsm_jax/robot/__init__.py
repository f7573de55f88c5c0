"""A robot is a file: joints, limits, bodies, end effector, scene box, cameras and the exact
ground truth of its geometry."""
