"""Data-set formats: readers of the files each data set ships, one module per format.

`kitti` (KITTI raw: folder layout, split files, Velodyne scans), `kitti_calibration` (its
calibration files), `mannequin` (Mannequin Challenge camera tracks), `frames` (image folders and
videos); `parsing` holds the number and rotation checks they share. These modules know file
layouts and nothing about preprocessing, training or evaluation: they import only rmd_tf's base
modules, NumPy and OpenCV.
"""
