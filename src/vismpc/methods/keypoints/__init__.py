"""Keypoints into the Future: dense descriptors, keypoint sets, keypoint dynamics and world model."""
