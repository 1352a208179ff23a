"""Stage 2, where the camera went: features, matching, epipolar RANSAC, pose refinement, keyframe tracking, odometry."""
