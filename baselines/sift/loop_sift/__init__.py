"""SIFT + generalized Hough + rigid RANSAC baseline for LOOP."""
