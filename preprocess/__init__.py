"""Preprocessing: turns raw data sets (KITTI raw, Mannequin Challenge, COLMAP models) into manifests."""
