"""OpenCV's own calibration of chessboard photos, by the recipe of its calibration sample:
findChessboardCorners (adaptive threshold, normalized image), cornerSubPix 11x11, then
calibrateCamera with default flags, through the Python bindings (an OpenCV build independent
of the one evsbox links). Prints JSON: fx, fy, cx, cy, dist, rms_px, views.

usage: opencv_reference.py DIR COLS ROWS [EXCLUDED_FILE_NAME ...]
"""
import glob
import json
import sys

import cv2
import numpy as np


def main():
    folder, cols, rows = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
    excluded = set(sys.argv[4:])
    board = np.zeros((rows * cols, 3), np.float32)
    board[:, :2] = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    objects, images, size = [], [], None
    files = sorted(glob.glob(folder + "/*.jpg") + glob.glob(folder + "/*.png"))
    for name in files:
        if name.rsplit("/", 1)[-1] in excluded:
            continue
        gray = cv2.imread(name, cv2.IMREAD_GRAYSCALE)
        size = gray.shape[::-1]
        found, corners = cv2.findChessboardCorners(
            gray, (cols, rows), cv2.CALIB_CB_ADAPTIVE_THRESH + cv2.CALIB_CB_NORMALIZE_IMAGE
        )
        if not found:
            continue
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 30, 0.001)
        corners = cv2.cornerSubPix(gray, corners, (11, 11), (-1, -1), criteria)
        objects.append(board)
        images.append(corners)
    rms, k, dist, _, _ = cv2.calibrateCamera(objects, images, size, None, None)
    print(
        json.dumps(
            {
                "fx": k[0, 0],
                "fy": k[1, 1],
                "cx": k[0, 2],
                "cy": k[1, 2],
                "dist": dist.ravel().tolist(),
                "rms_px": rms,
                "views": len(images),
            }
        )
    )


if __name__ == "__main__":
    main()
