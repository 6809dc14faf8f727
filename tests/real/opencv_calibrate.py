"""OpenCV's own calibration of a folder of photos, the way its tutorial does it: findChessboardCorners,
cornerSubPix (11x11 window), calibrateCamera with the default 5-coefficient model. Prints one JSON line.

Usage: python3 opencv_calibrate.py DIR COLS ROWS SQUARE_MM  (run with Debian's python3-opencv, OpenCV 4.6)
"""
import glob
import json
import os
import sys

import cv2
import numpy as np

folder, cols, rows, square = sys.argv[1], int(sys.argv[2]), int(sys.argv[3]), float(sys.argv[4])
objp = np.zeros((cols * rows, 3), np.float32)
objp[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2) * square
obj, img, used, size = [], [], [], None
for path in sorted(glob.glob(os.path.join(folder, "*.jpg")) + glob.glob(os.path.join(folder, "*.png"))):
    gray = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    size = gray.shape[::-1]
    ok, corners = cv2.findChessboardCorners(gray, (cols, rows), None)
    if not ok:
        continue
    corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1),
                               (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001))
    obj.append(objp)
    img.append(corners)
    used.append(os.path.basename(path))
rms, k, d, _, _ = cv2.calibrateCamera(obj, img, size, None, None)
print(json.dumps({"opencv": cv2.__version__, "rms_px": rms, "images_used": used, "camera_matrix": k.tolist(),
                  "distortion": d.ravel().tolist()}))
