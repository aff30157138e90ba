"""The HLoc-style peer of tests/real_photos_against_a_colmap_peer_e2e.rs, built on pycolmap (COLMAP 4):
SIFT (up to 8192 features), every image matched to every other (exhaustive, geometrically
verified), points triangulated from the reference images with their known poses, and each
query placed by LO-RANSAC + refinement (estimate_and_refine_absolute_pose) on its 2D-3D
matches through the 10 reference images with the most of them. Prints one JSON line per query:
{"image", "position" (camera centre), "orientation" (world-from-camera qw,qx,qy,qz), "inliers"}.
Several splits (query sets separated by ';') share one database: features and matches do not
depend on the split; each split's reference is triangulated on its own.

usage: colmap_peer.py IMAGES_DIR COLMAP_MODEL_DIR(with every pose) WORK_DIR QUERY_NAME,…[;QUERY_NAME,…]
"""
import json, os, sys, time
import numpy as np
import pycolmap

images, model_dir, work = sys.argv[1], sys.argv[2], sys.argv[3]
splits = [part.split(",") for part in sys.argv[4].split(";")]
os.makedirs(work, exist_ok=True)
started = time.time()
full = pycolmap.Reconstruction(model_dir)
camera = next(iter(full.cameras.values()))
names = sorted(img.name for img in full.images.values())
db_path = os.path.join(work, "database.db")
reader = pycolmap.ImageReaderOptions()
reader.camera_model = "PINHOLE"
reader.camera_params = ",".join(str(p) for p in camera.params)
extraction = pycolmap.FeatureExtractionOptions()
extraction.sift.max_num_features = 8192
pycolmap.extract_features(db_path, images, image_names=names, camera_mode=pycolmap.CameraMode.SINGLE,
                          reader_options=reader, extraction_options=extraction, device=pycolmap.Device.cpu)
pycolmap.match_exhaustive(db_path, device=pycolmap.Device.cpu)
db = pycolmap.Database.open(db_path)
db_id = {img.name: img.image_id for img in db.read_all_images()}
by_name = {img.name: img for img in full.images.values()}
def place_split(k, queries):
    # The reference model under the database's image ids (poses only), then triangulated.
    ref_dir = os.path.join(work, f"reference{k}")
    os.makedirs(ref_dir, exist_ok=True)
    with open(os.path.join(ref_dir, "cameras.txt"), "w") as f:
        f.write(f"1 PINHOLE {camera.width} {camera.height} " + " ".join(str(p) for p in camera.params) + "\n")
    with open(os.path.join(ref_dir, "images.txt"), "w") as f:
        for name in names:
            if name in queries:
                continue
            pose = by_name[name].cam_from_world()
            q = pose.rotation.quat  # x, y, z, w
            t = pose.translation
            f.write(f"{db_id[name]} {q[3]} {q[0]} {q[1]} {q[2]} {t[0]} {t[1]} {t[2]} 1 {name}\n\n")
    open(os.path.join(ref_dir, "points3D.txt"), "w").close()
    reference = pycolmap.Reconstruction(ref_dir)
    tri_dir = os.path.join(work, f"triangulated{k}")
    os.makedirs(tri_dir, exist_ok=True)
    reference = pycolmap.triangulate_points(reference, db_path, images, tri_dir)
    print(f"peer, split {k}: {reference.num_points3D()} points in {time.time() - started:.1f} s", file=sys.stderr)
    ref_ids = {db_id[n] for n in names if n not in queries}
    for name in queries:
        qid = db_id[name]
        keypoints = db.read_keypoints(qid)[:, :2]
        per_image = []
        for rid in ref_ids:
            geometry = db.read_two_view_geometry(qid, rid) if db.exists_two_view_geometry(qid, rid) else None
            if geometry is None or len(geometry.inlier_matches) == 0:
                continue
            matches = geometry.inlier_matches
            ref_image = reference.images[rid]
            pairs = []
            for a, b in matches:
                point2d = ref_image.points2D[int(b)]
                if point2d.has_point3D():
                    pairs.append((int(a), point2d.point3D_id))
            per_image.append(pairs)
        per_image.sort(key=len, reverse=True)
        chosen = {}
        for pairs in per_image[:10]:
            for a, pid in pairs:
                chosen.setdefault(a, pid)
        p2 = np.array([keypoints[a] for a in chosen], dtype=np.float64)
        p3 = np.array([reference.points3D[pid].xyz for pid in chosen.values()], dtype=np.float64)
        answer = pycolmap.estimate_and_refine_absolute_pose(p2, p3, reference.cameras[1]) if len(p2) >= 4 else None
        if answer is None:
            print(json.dumps({"image": name, "error": "not localized"}))
            continue
        cam_from_world = answer["cam_from_world"]
        world_from_cam = cam_from_world.inverse()
        q = world_from_cam.rotation.quat
        print(json.dumps({"image": name, "position": list(world_from_cam.translation),
                          "orientation": [q[3], q[0], q[1], q[2]], "inliers": int(answer["num_inliers"])}))


for k, queries in enumerate(splits):
    place_split(k, queries)
