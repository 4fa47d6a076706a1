"""BOLD (line-segment descriptors) + generalized Hough + rigid RANSAC baseline for LOOP."""
