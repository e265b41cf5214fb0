#!/usr/bin/env python3
"""Generates opencv_reference.json: what OpenCV itself computes for the lens models of
src/camera/lens.rs, the truth its tests compare against.

For each camera: a grid of 3-D points in the camera frame (inside the valid field of view) and
their pixels from cv2.projectPoints / cv2.fisheye.projectPoints (rvec = tvec = 0), and a grid of
interior pixels with their undistorted normalised coordinates from cv2.undistortPoints (with criteria) /
cv2.fisheye.undistortPoints, iterated to convergence (OpenCV's default of 5 / 10 iterations does
not converge for strong distortion).

It also writes opencv_pnp_reference.json: OpenCV's board poses for the shared checkerboard images,
from the corners in ../shared/data/checkerboards/opencv_reference_corners.json
(findChessboardCorners+cornerSubPix): for the pinhole images cv2.solvePnP (SOLVEPNP_IPPE) refined by
cv2.solvePnPRefineLM to convergence (the minimum of the pixel reprojection error, the cost planecal's
PnP minimises too), for the fisheye images cv2.fisheye.solvePnP (which minimises the error of the
undistorted points instead, so it is a nearby but not identical optimum).

Run:  python3 -m venv /tmp/cvenv && /tmp/cvenv/bin/pip install opencv-python-headless numpy
      /tmp/cvenv/bin/python src/camera/testdata/gen_opencv_reference.py
"""
import json
import math
import os

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
CRITERIA = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-17)
# fisheye: epsilon is on the change of theta (radians) and a point that does not reach it is marked
# invalid (-1e6), so it must be reachable in floating point.
CRITERIA_FISHEYE = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 1000, 1e-14)

CAMERAS = [
    {
        # The shared OpenCV sample camera (../shared/data/checkerboards/opencv/left_intrinsics.yml):
        # strong barrel distortion.
        "name": "opencv_left_plumb_bob",
        "model": "plumb_bob",
        "width": 640, "height": 480,
        "K": [535.91573396163199, 0.0, 342.28315473308373,
              0.0, 535.91573396163199, 235.57082909788173, 0.0, 0.0, 1.0],
        "D": [-0.26637260909660682, -0.038588898922304653, 0.0017831947042852964,
              -0.00028122100441115472, 0.23839153080878486],
        "max_tan": 0.9,
    },
    {
        # A wide-angle camera as ROS calibrates them with the rational model (made-up but of the
        # magnitude real rational_polynomial calibrations have).
        "name": "wide_rational_polynomial",
        "model": "rational_polynomial",
        "width": 1280, "height": 800,
        "K": [620.5, 0.0, 641.2, 0.0, 619.8, 398.7, 0.0, 0.0, 1.0],
        "D": [1.8, 0.6, 0.0007, -0.0004, 0.01, 2.2, 1.1, 0.09],
        "max_tan": 1.4,
    },
    {
        # The ACFR fisheye (../shared/data/checkerboards/acfr_fisheye/camera_info.yaml).
        "name": "acfr_fisheye_equidistant",
        "model": "equidistant",
        "width": 1920, "height": 1208,
        "K": [1176.93, 0.0, 962.275, 0.0, 1177.72, 612.725, 0.0, 0.0, 1.0],
        "D": [-0.0540096, -0.0784275, 0.0959641, -0.0515253],
        "max_theta": 1.15,
    },
    {
        # The same fisheye with a small skew (OpenCV's alpha), to exercise the skew term.
        "name": "acfr_fisheye_equidistant_skewed",
        "model": "equidistant",
        "width": 1920, "height": 1208,
        "K": [1176.93, 0.0, 962.275, 0.0, 1177.72, 612.725, 0.0, 0.0, 1.0],
        "D": [-0.0540096, -0.0784275, 0.0959641, -0.0515253],
        "alpha": 0.002,
        "max_theta": 1.15,
    },
]


def points_for(cam):
    pts = []
    for depth in (0.3, 1.7, 6.0):
        for i in range(11):
            for j in range(9):
                if cam["model"] == "equidistant":
                    theta = cam["max_theta"] * i / 10.0
                    phi = 2.0 * math.pi * j / 9.0 + 0.1
                    d = np.array([math.sin(theta) * math.cos(phi),
                                  math.sin(theta) * math.sin(phi), math.cos(theta)])
                    pts.append(list(d * depth))
                else:
                    m = cam["max_tan"]
                    x = -m + 2 * m * i / 10.0
                    y = -0.75 * m + 1.5 * m * j / 8.0
                    pts.append([x * depth, y * depth, depth])
    return np.array(pts, dtype=np.float64)


def pixels_for(cam):
    w, h = cam["width"], cam["height"]
    px = []
    for i in range(13):
        for j in range(10):
            # interior: 5 % margin
            px.append([0.05 * w + 0.9 * w * i / 12.0, 0.05 * h + 0.9 * h * j / 9.0])
    return np.array(px, dtype=np.float64)


def main():
    out = {"opencv_version": cv2.__version__, "numpy_version": np.__version__, "cameras": []}
    for cam in CAMERAS:
        K = np.array(cam["K"], dtype=np.float64).reshape(3, 3)
        D = np.array(cam["D"], dtype=np.float64)
        pts = points_for(cam)
        rvec = np.zeros(3)
        tvec = np.zeros(3)
        px = pixels_for(cam)
        if cam["model"] == "equidistant":
            alpha = cam.get("alpha", 0.0)
            proj, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K, D, alpha=alpha)
            # cv2.fisheye.undistortPoints ignores K[0][1] (it has no alpha), so the skew is removed
            # from the pixels first: u = fx (x' + alpha y') + cx, the definition projectPoints uses.
            Ks = K.copy()
            Ks[0, 1] = alpha * K[0, 0]
            yd = (px[:, 1] - K[1, 2]) / K[1, 1]
            unskewed = px.copy()
            unskewed[:, 0] = px[:, 0] - alpha * K[0, 0] * yd
            und = cv2.fisheye.undistortPoints(unskewed.reshape(-1, 1, 2), K, D, criteria=CRITERIA_FISHEYE)
            K_out = Ks
        else:
            proj, _ = cv2.projectPoints(pts.reshape(-1, 1, 3), rvec, tvec, K, D)
            und = cv2.undistortPoints(px.reshape(-1, 1, 2), K, D, None, None, None, CRITERIA)
            K_out = K
        out["cameras"].append({
            "name": cam["name"],
            "model": cam["model"],
            "width": cam["width"], "height": cam["height"],
            "K": [float(v) for v in K_out.reshape(-1)],
            "D": [float(v) for v in D],
            "points": pts.tolist(),
            "pixels": proj.reshape(-1, 2).tolist(),
            "undistort_pixels": px.tolist(),
            "undistorted": und.reshape(-1, 2).tolist(),
        })
    with open(os.path.join(HERE, "opencv_reference.json"), "w") as f:
        json.dump(out, f, indent=None, separators=(",", ":"))
        f.write("\n")


def shared_data():
    beside = os.path.join(HERE, "..", "..", "..", "..", "shared", "data")
    return beside if os.path.isdir(beside) else "/work/shared/data"


def pnp_reference():
    data = shared_data()
    corners = json.load(open(os.path.join(data, "checkerboards", "opencv_reference_corners.json")))
    fs = cv2.FileStorage(os.path.join(data, "checkerboards", "opencv", "left_intrinsics.yml"),
                         cv2.FILE_STORAGE_READ)
    K_left = fs.getNode("camera_matrix").mat()
    D_left = fs.getNode("distortion_coefficients").mat()
    square_left = fs.getNode("square_size").real()
    fish = {"K": np.array([1176.93, 0.0, 962.275, 0.0, 1177.72, 612.725, 0.0, 0.0, 1.0]).reshape(3, 3),
            "D": np.array([-0.0540096, -0.0784275, 0.0959641, -0.0515253])}
    out = {"opencv_version": cv2.__version__, "detector": "findChessboardCorners+cornerSubPix",
           "views": []}
    lm = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 200, 1e-15)
    for name, img in corners["images"].items():
        det = img["detectors"]["findChessboardCorners+cornerSubPix"]
        if not det["found"]:
            continue
        cols, rows = img["pattern_size"]
        fisheye = name.startswith("acfr_fisheye")
        square = 0.095 if fisheye else square_left
        obj = np.array([[c * square, r * square, 0.0] for r in range(rows) for c in range(cols)])
        px = np.array(det["corners"], dtype=np.float64)
        if fisheye:
            ok, rvec, tvec = cv2.fisheye.solvePnP(obj.reshape(-1, 1, 3), px.reshape(-1, 1, 2),
                                                  fish["K"], fish["D"])
            method = "cv2.fisheye.solvePnP"
        else:
            ok, rvec, tvec = cv2.solvePnP(obj, px, K_left, D_left, flags=cv2.SOLVEPNP_IPPE)
            rvec, tvec = cv2.solvePnPRefineLM(obj, px, K_left, D_left, rvec, tvec, lm)
            method = "cv2.solvePnP(IPPE) + cv2.solvePnPRefineLM"
        out["views"].append({"image": name, "square_m": square, "pattern_size": [cols, rows],
                             "method": method, "rvec": rvec.reshape(-1).tolist(),
                             "tvec": tvec.reshape(-1).tolist()})
    with open(os.path.join(HERE, "opencv_pnp_reference.json"), "w") as f:
        json.dump(out, f, indent=1)
        f.write("\n")


if __name__ == "__main__":
    main()
    pnp_reference()
