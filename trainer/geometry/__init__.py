"""Geometry for training and evaluation: ground-truth correspondences and pose recovery (Umeyama, RANSAC, ICP)."""
