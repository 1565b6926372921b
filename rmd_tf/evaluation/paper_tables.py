"""The published rows of the paper's result tables, for side-by-side comparison.

Transcribed from RealMonoDepth (Ocal & Mustafa), Tables 4 (KITTI Eigen),
5 (Make3D, NYUDv2) and 7 (TUM dynamic objects). These are the numbers the
papers report, not runs of this project. "RMS(log)" in Table 4 is the
natural-log RMSE (the values match Monodepth2's definition), which is
`rmse_log` here.

Each table: (columns as metric keys, rows of (method, supervision, training set, values)).
"""

from __future__ import annotations

#: table column header -> metric key of rmd_tf.evaluation.metrics
COLUMN_NAMES = {"abs_rel": "Abs Rel", "sq_rel": "Sq Rel", "rmse": "RMS", "rmse_log": "RMS(log)"}

KITTI = (
    ("abs_rel", "sq_rel", "rmse", "rmse_log"),
    (
        ("Eigen", "Depth", "KITTI", (0.203, 1.548, 6.31, 0.282)),
        ("Liu", "Depth", "KITTI", (0.202, 1.614, 6.52, 0.275)),
        ("Fu", "Depth", "KITTI", (0.072, 0.307, 2.73, 0.120)),
        ("Eigen", "Depth", "NYU", (0.521, 5.016, 10.37, 0.510)),
        ("Liu", "Depth", "NYU", (0.540, 5.059, 10.10, 0.526)),
        ("Laina", "Depth", "NYU", (0.515, 5.049, 10.07, 0.527)),
        ("Liu", "Depth", "Make3D", (0.362, 3.465, 8.70, 0.447)),
        ("Laina", "Depth", "Make3D", (0.339, 3.136, 8.68, 0.422)),
        ("Chen", "Depth", "DIW", (0.393, 3.260, 7.12, 0.474)),
        ("Li", "Depth", "Megadepth", (0.368, 2.587, 6.68, 0.414)),
        ("Garg", "Pose", "KITTI", (0.152, 1.226, 5.85, 0.246)),
        ("Monodepth", "Pose", "KITTI", (0.148, 1.334, 5.93, 0.247)),
        ("DDVO", "", "KITTI", (0.151, 1.257, 5.58, 0.228)),
        ("GeoNet", "", "KITTI", (0.149, 1.060, 5.57, 0.226)),
        ("Struct2depth", "", "KITTI", (0.141, 1.026, 5.29, 0.215)),
        ("Zhou", "", "KITTI", (0.208, 1.768, 6.86, 0.283)),
        ("Zhou", "", "CS", (0.267, 2.686, 7.58, 0.334)),
        ("3Net", "Pose", "KITTI", (0.129, 0.996, 5.28, 0.223)),
        ("Monodepth2 (640x192)", "Pose", "KITTI", (0.109, 0.873, 4.960, 0.209)),
        ("RealMonoDepth (paper)", "Pose", "KITTI", (0.109, 0.928, 4.99, 0.199)),
        ("RealMonoDepth (paper)", "Pose", "MC", (0.276, 2.563, 9.17, 0.386)),
        ("RealMonoDepth (paper)", "Pose", "MC+KITTI", (0.108, 0.855, 5.15, 0.204)),
    ),
)

MAKE3D = (
    ("abs_rel", "rmse"),
    (
        ("Xu", "Depth", "Make3D", (0.184, 4.38)),
        ("Li", "Depth", "Make3D", (0.278, 7.19)),
        ("Laina", "Depth", "Make3D", (0.176, 4.45)),
        ("Liu (2015)", "Depth", "Make3D", (0.314, 8.60)),
        ("Liu (2014)", "Depth", "Make3D", (0.335, 9.49)),
        ("Laina", "Depth", "NYU", (0.669, 7.31)),
        ("Liu", "Depth", "NYU", (0.669, 7.20)),
        ("Eigen", "Depth", "NYU", (0.505, 6.89)),
        ("Chen", "Depth", "DIW", (0.550, 7.25)),
        ("Li", "Depth", "Megadepth", (0.402, 6.23)),
        ("Monodepth", "Pose", "KITTI", (0.525, 9.88)),
        ("Monodepth2", "Pose", "KITTI", (0.322, 7.42)),
        ("Zhou", "", "KITTI", (0.651, 8.39)),
        ("DDVO", "", "KITTI", (0.387, 8.09)),
        ("RealMonoDepth (paper)", "Pose", "KITTI", (0.295, 7.10)),
        ("RealMonoDepth (paper)", "Pose", "MC", (0.346, 7.70)),
        ("RealMonoDepth (paper)", "Pose", "MC+KITTI", (0.289, 6.92)),
    ),
)

NYU = (
    ("abs_rel", "rmse"),
    (
        ("Xu", "Depth", "NYU", (0.121, 0.586)),
        ("Li", "Depth", "NYU", (0.139, 0.505)),
        ("Laina", "Depth", "NYU", (0.129, 0.583)),
        ("Liu (2015)", "Depth", "NYU", (0.230, 0.824)),
        ("Liu (2014)", "Depth", "NYU", (0.335, 1.06)),
        ("Eigen (2014)", "Depth", "NYU", (0.215, 0.907)),
        ("Eigen (2015)", "Depth", "NYU", (0.158, 0.641)),
        ("Roy", "Depth", "NYU", (0.187, 0.744)),
        ("Wang", "Depth", "NYU", (0.220, 0.745)),
        ("Jafari", "Depth", "NYU", (0.157, 0.673)),
        ("Monodepth2", "Pose", "KITTI", (0.342, 1.183)),
        ("RealMonoDepth (paper)", "Pose", "KITTI", (0.300, 1.005)),
        ("RealMonoDepth (paper)", "Pose", "MC", (0.201, 0.718)),
        ("RealMonoDepth (paper)", "Pose", "MC+KITTI", (0.193, 0.686)),
    ),
)

TUM = (
    ("abs_rel", "rmse"),
    (
        ("Xu", "Depth", "NYU", (0.274, 1.085)),
        ("Laina", "Depth", "NYU", (0.223, 0.947)),
        ("Chen", "Depth", "NYU+DIW", (0.262, 1.004)),
        ("DeMoN", "Depth", "TUM RGBD+MVS", (0.220, 0.866)),
        ("Fu", "Depth", "NYU", (0.194, 0.925)),
        ("Li (single image)", "Depth", "MC", (0.204, 0.840)),
        ("Monodepth2", "Pose", "KITTI", (0.427, 1.616)),
        ("RealMonoDepth (paper)", "Pose", "KITTI", (0.388, 1.533)),
        ("RealMonoDepth (paper)", "Pose", "MC", (0.207, 0.973)),
        ("RealMonoDepth (paper)", "Pose", "MC+KITTI", (0.201, 1.025)),
    ),
)

#: benchmark key -> (paper table number, table)
PAPER_TABLES = {
    "kitti_eigen": ("Table 4", KITTI),
    "make3d": ("Table 5 (left)", MAKE3D),
    "nyu": ("Table 5 (right)", NYU),
    "tum": ("Table 7", TUM),
}

#: Table 3 (ablation): test set -> metric -> (MC w/o ST, MC ST, MC+KITTI w/o ST, MC+KITTI ST)
ABLATION = {
    "kitti_eigen": {"abs_rel": (0.426, 0.276, 0.116, 0.108), "sq_rel": (4.933, 2.563, 0.864, 0.855)},
    "make3d": {"abs_rel": (0.424, 0.346, 0.347, 0.289), "rmse": (8.771, 7.70, 7.64, 6.92)},
    "nyu": {"abs_rel": (0.282, 0.201, 0.333, 0.193), "rmse": (0.921, 0.718, 1.347, 0.686)},
    "tum": {"abs_rel": (0.252, 0.207, 0.273, 0.201), "rmse": (1.050, 0.973, 1.133, 1.025)},
}
