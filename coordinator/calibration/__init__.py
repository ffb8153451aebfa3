"""The data pipeline of seed chapter 3: cameras from labelled keypoints (eq. 3.1),
poses from keypoints (eq. 3.2), the hand shape (eq. 3.5) and ground truth by
annealing (eq. 3.6)."""
