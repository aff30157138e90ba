"""COLMAP models made and read by COLMAP itself (pycolmap 4.2.1, pinned in
deploy/test-prereqs.sh), for the map import/export round trip.

Usage:
  colmap_models.py make OUT_DIR       writes OUT_DIR/txt and OUT_DIR/bin: a synthetic
                                      reconstruction from COLMAP's own generator (two rigs of
                                      OPENCV and SIMPLE_RADIAL cameras, 60 points)
  colmap_models.py compare A B        reads both models with pycolmap and prints a JSON report
                                      of their differences (exit 0 when equal)
"""

import json
import sys

import numpy as np
import pycolmap


def make(out):
    pycolmap.set_random_seed(7)
    o = pycolmap.SyntheticDatasetOptions()
    o.num_rigs = 2
    o.num_cameras_per_rig = 1
    o.num_frames_per_rig = 4
    o.num_points3D = 60
    o.num_points2D_without_point3D = 5
    o.camera_model_id = pycolmap.CameraModelId.OPENCV
    o.camera_params = [1100.0, 1090.0, 512.0, 384.0, -0.05, 0.01, 0.001, -0.002]
    rec = pycolmap.synthesize_dataset(o)
    # Give points colours so the round trip has something to carry.
    for pid, p in rec.points3D.items():
        p.color = np.array([pid % 256, (pid * 7) % 256, (pid * 13) % 256], dtype=np.uint8)
    import os
    for sub in ("txt", "bin"):
        os.makedirs(os.path.join(out, sub), exist_ok=True)
    rec.write_text(os.path.join(out, "txt"))
    rec.write_binary(os.path.join(out, "bin"))
    print(json.dumps({"cameras": rec.num_cameras(), "images": rec.num_images(), "points": rec.num_points3D()}))


def compare(a_dir, b_dir):
    a = pycolmap.Reconstruction(a_dir)
    b = pycolmap.Reconstruction(b_dir)
    diffs = []
    if sorted(a.cameras) != sorted(b.cameras):
        diffs.append("camera ids differ")
    for cid, ca in a.cameras.items():
        cb = b.cameras[cid] if cid in b.cameras else None
        if cb is None:
            continue
        if ca.model != cb.model or ca.width != cb.width or ca.height != cb.height or not np.array_equal(ca.params, cb.params):
            diffs.append(f"camera {cid} differs")
    if sorted(a.images) != sorted(b.images):
        diffs.append("image ids differ")
    for iid, ia in a.images.items():
        ib = b.images[iid] if iid in b.images else None
        if ib is None:
            continue
        pa = ia.cam_from_world() if callable(ia.cam_from_world) else ia.cam_from_world
        pb = ib.cam_from_world() if callable(ib.cam_from_world) else ib.cam_from_world
        if ia.name != ib.name or ia.camera_id != ib.camera_id:
            diffs.append(f"image {iid} name/camera differ")
        if not np.array_equal(pa.rotation.quat, pb.rotation.quat) or not np.array_equal(pa.translation, pb.translation):
            diffs.append(f"image {iid} pose differs")
        xa = np.array([[p.xy[0], p.xy[1], p.point3D_id] for p in ia.points2D])
        xb = np.array([[p.xy[0], p.xy[1], p.point3D_id] for p in ib.points2D])
        if not np.array_equal(xa, xb):
            diffs.append(f"image {iid} points2D differ")
    if sorted(a.points3D) != sorted(b.points3D):
        diffs.append("point ids differ")
    for pid, qa in a.points3D.items():
        qb = b.points3D[pid] if pid in b.points3D else None
        if qb is None:
            continue
        ta = sorted((e.image_id, e.point2D_idx) for e in qa.track.elements)
        tb = sorted((e.image_id, e.point2D_idx) for e in qb.track.elements)
        if not np.array_equal(qa.xyz, qb.xyz) or not np.array_equal(qa.color, qb.color) or qa.error != qb.error or ta != tb:
            diffs.append(f"point {pid} differs")
    print(json.dumps({"cameras": a.num_cameras(), "images": a.num_images(), "points": a.num_points3D(), "differences": diffs[:20]}))
    sys.exit(0 if not diffs else 1)


if __name__ == "__main__":
    if sys.argv[1] == "make":
        make(sys.argv[2])
    else:
        compare(sys.argv[2], sys.argv[3])
