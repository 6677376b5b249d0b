"""Keypoints: keypoints.json and CUB parts reading, the transfer on a hand-made cube, PCK of synthetic runs."""
from __future__ import annotations

import json
import logging
import math
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import scipy.io
import torch
import trimesh

import test_collection as TC  # the CMR .mat struct writer
import test_evaluate as TE  # small-run helpers (OBJ writer, rotations, the evaluate script)
from deformable.cameras import PixelCamera, quat_from_axis_angle, quat_to_matrix
from fitter.results import evaluate as E
from fitter import synthetic as syn
from fitter.inputs.collection import load_collection
from fitter.inputs.keypoints import (
    cub_parts_to_keypoints,
    front_surface_points,
    keypoint_transfer_pck,
    mask_box_size,
    read_keypoints_json,
)


# ----------------------------------------------------------------------------------------------------------------
# Transfer on a hand-made case
# ----------------------------------------------------------------------------------------------------------------
def _cube() -> tuple[np.ndarray, np.ndarray]:
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0))  # [-1, 1]^3, 8 vertices, 12 faces
    return np.asarray(box.vertices, dtype=np.float64), np.asarray(box.faces, dtype=np.int64)


def _ry(deg: float) -> np.ndarray:
    return quat_to_matrix(quat_from_axis_angle((0.0, 1.0, 0.0), torch.tensor(math.radians(deg), dtype=torch.float64))).numpy()


def _surface_point(verts, faces, face, bary) -> np.ndarray:
    return np.einsum("pk,pkc->pc", bary, verts[faces[face]])


def test_front_surface_point_is_the_nearest_and_misses_go_to_the_silhouette():
    v, f = _cube()
    cam = PixelCamera(np.eye(3), 10.0, np.array([50.0, 50.0]))  # the cube covers [40, 60]^2, z = -1 in front
    px = np.array([[53.0, 47.0], [70.0, 52.0], [50.0, 35.0]])
    face, bary, miss = front_surface_points(v, f, cam, px)
    np.testing.assert_allclose(bary.sum(axis=1), 1.0)
    assert (bary >= -1e-12).all()
    X = _surface_point(v, f, face, bary)
    # inside: the front face z = -1 at that pixel, not the back one; outside: the nearest silhouette point
    # ((60, 52) and (50, 40)), front-most along the side faces seen edge-on
    np.testing.assert_allclose(X, [[0.3, -0.3, -1.0], [1.0, 0.2, -1.0], [0.0, -1.0, -1.0]], atol=1e-12)
    assert miss.tolist() == [False, True, True]
    # seen from behind the front is z = +1
    back = PixelCamera(_ry(180.0), 10.0, np.array([50.0, 50.0]))
    face, bary, _ = front_surface_points(v, f, back, px[:1])
    np.testing.assert_allclose(_surface_point(v, f, face, bary), [[-0.3, -0.3, 1.0]], atol=1e-12)


def test_transfer_between_two_cubes_has_the_known_answer():
    v, f = _cube()
    vb = v * [2.0, 1.0, 1.0]  # same topology; a linear map keeps each face's barycentrics
    cam_a = PixelCamera(np.eye(3), 10.0, np.array([50.0, 50.0]))
    th = 30.0
    cam_b = PixelCamera(TE._rz(th), 8.0, np.array([90.0, 70.0]))  # about the viewing axis: z = -1 still in front
    # A's keypoints: 0 inside, 1 off the silhouette (lands on (1, 0.2, -1)), 2 invisible in A, 3 invisible in B
    kp_a = np.array([[53.0, 47.0, 1], [70.0, 52.0, 1], [50.0, 50.0, 0], [45.0, 45.0, 1]])
    x0 = cam_b.project(np.array([[0.6, -0.3, -1.0]]))[0, :2]
    x1 = cam_b.project(np.array([[2.0, 0.2, -1.0]]))[0, :2]
    normal = np.array([math.cos(math.radians(th)), math.sin(math.radians(th))])  # B's x = +2 edge, outward
    box = np.array([80.0, 100.0])  # thresholds 8 (A) and 10 (B) pixels
    for off1, expected in ((15.0, 0.5), (5.0, 0.75)):
        kp_b = np.array([[*x0, 1], [*(x1 + off1 * normal), 1], [0.0, 0.0, 1], [0.0, 0.0, 0]])
        r = keypoint_transfer_pck([v, vb], f, [cam_a, cam_b], np.stack([kp_a, kp_b]), box)
        # A -> B: keypoint 0 exact, keypoint 1 off1 away (10 allowed). B -> A: keypoint 0 back onto A's exactly;
        # B's keypoint 1 is outside B's silhouette, moves to x1, lands on (60, 52): 10 from A's, 8 allowed.
        assert r["pck"] == pytest.approx(expected)
        assert r["n_keypoints"] == 4 and r["n_pairs"] == 2 and r["n_instances"] == 2
        assert r["source_misses"] == 3  # visible keypoints off their own silhouette: A's 1, B's 1 and B's 2
        assert r["per_keypoint"] == [1.0, expected * 2 - 1.0, None, None]
    # a stricter alpha fails the 5 px transfer too; no pairs with fewer than two instances
    assert keypoint_transfer_pck([v, vb], f, [cam_a, cam_b], np.stack([kp_a, kp_b]), box, alpha=0.04)["pck"] == 0.5
    one = keypoint_transfer_pck([v], f, [cam_a], kp_a[None], box[:1])
    assert one["pck"] is None and one["n_keypoints"] == 0
    with pytest.raises(ValueError, match="keypoints"):
        keypoint_transfer_pck([v, vb], f, [cam_a, cam_b], kp_a[None], box)


def test_mask_box_size():
    m = np.zeros((30, 40))
    m[5:12, 10:31] = 1
    assert mask_box_size(m) == (21.0, 7.0)
    assert mask_box_size(np.zeros((4, 4))) == (0.0, 0.0)


# ----------------------------------------------------------------------------------------------------------------
# Reading keypoints.json and CUB parts
# ----------------------------------------------------------------------------------------------------------------
def _folder(root: Path, ids=("a", "b", "c")) -> Path:
    (root / "images").mkdir(parents=True)
    (root / "masks").mkdir()
    for i in ids:
        cv2.imwrite(str(root / "images" / f"{i}.png"), np.full((20, 24, 3), 100, np.uint8))
        m = np.zeros((20, 24), np.uint8)
        m[4:15, 6:20] = 255
        cv2.imwrite(str(root / "masks" / f"{i}.png"), m)
    return root


def test_keypoints_json_good_file(tmp_path):
    root = _folder(tmp_path / "c")
    kp = {"a": [[1.5, 2.5, 1], [3.0, 4.0, 0]], "b": [[5, 6, True], [None, None, False]]}
    (root / "keypoints.json").write_text(json.dumps(kp))
    col = load_collection(root)
    assert sorted(col.keypoints) == ["a", "b"]  # "c" has none: absent, not an error
    np.testing.assert_array_equal(col.keypoints["a"], [[1.5, 2.5, 1.0], [3.0, 4.0, 0.0]])
    assert col.keypoints["b"].dtype == np.float64 and col.keypoints["b"][0].tolist() == [5.0, 6.0, 1.0]
    assert col.keypoints["b"][1, 2] == 0.0 and np.isnan(col.keypoints["b"][1, :2]).all()
    assert load_collection(_folder(tmp_path / "none")).keypoints == {}


@pytest.mark.parametrize("text, what", [
    ("{not json", "cannot read keypoints"),
    ("[[1, 2, 1]]", "expected an object"),
])
def test_keypoints_json_unreadable_file_warns_and_loads(tmp_path, caplog, text, what):
    root = _folder(tmp_path / "c")
    (root / "keypoints.json").write_text(text)
    with caplog.at_level(logging.WARNING):
        col = load_collection(root)
    assert col.keypoints == {} and len(col) == 3
    assert any(what in r.message and "keypoints.json" in r.message for r in caplog.records)


def test_keypoints_json_bad_entries_are_skipped_by_name(tmp_path, caplog):
    root = _folder(tmp_path / "c")
    kp = {
        "a": [[1, 2, 1], [3, 4, 1]],
        "b": [[1, 2, 1], [3, 4]],  # a row of two
        "c": [[1, 2, 1], [3, 4, 1], [5, 6, 1]],  # three keypoints where the others have two
        "zz": [[1, 2, 1], [3, 4, 1]],  # not an instance
    }
    (root / "keypoints.json").write_text(json.dumps(kp))
    with caplog.at_level(logging.WARNING):
        col = load_collection(root)
    assert sorted(col.keypoints) == ["a"]
    msgs = " | ".join(r.message for r in caplog.records)
    assert "keypoints.json: id 'b': keypoint 1: expected [x, y, visible]" in msgs
    assert "id 'c' has 3 keypoints but most ids have 2" in msgs
    assert "1 ids are not usable" in msgs and "zz" in msgs
    for bad in ([[None, 2, 1]], [[1, 2, "yes"]], [["1", 2, 1]], "nope", []):
        caplog.clear()
        assert read_keypoints_json_text(tmp_path, {"a": bad}) == {}
        assert "id 'a'" in caplog.text


def read_keypoints_json_text(tmp_path: Path, data) -> dict:
    p = tmp_path / "kp.json"
    p.write_text(json.dumps(data))
    return read_keypoints_json(p)


def test_cub_parts_conversion():
    parts = np.array([[11.0, 0.0, 5.0], [9.0, 0.0, 7.0], [1.0, 0.0, 1.0]])  # 3 x 3: columns are keypoints
    kp = cub_parts_to_keypoints(parts)
    np.testing.assert_array_equal(kp, [[10.5, 8.5, 1.0], [-0.5, -0.5, 0.0], [4.5, 6.5, 1.0]])
    assert cub_parts_to_keypoints(np.zeros((15, 3))).shape == (15, 3)  # accepts P x 3 too
    with pytest.raises(ValueError, match="3 x P"):
        cub_parts_to_keypoints(np.zeros((2, 15)))


def test_cub_mat_parts_are_read(tmp_path, caplog):
    """A CMR-style train .mat whose records carry parts (3 x 15, 1-based); one record's parts are malformed."""
    root = tmp_path
    (root / "images/001.Bird").mkdir(parents=True)
    data, sfm = root / "cachedir/cub/data", root / "cachedir/cub/sfm"
    data.mkdir(parents=True)
    sfm.mkdir(parents=True)
    rng = np.random.default_rng(0)
    X = rng.normal(size=(15, 3)) * 0.3  # 3-D keypoints in the SfM frame
    H, W = 60, 80
    images, annos, expect = [], [], {}
    for k, iid in enumerate(["Bird_0001_1", "Bird_0002_2", "Bird_0003_3"]):
        rel = f"001.Bird/{iid}.jpg"
        cv2.imwrite(str(root / "images" / rel), np.full((H, W, 3), 90, np.uint8))
        R = TC._rot(*rng.uniform(-1, 1, 3))
        s, trans = 30.0 + k, np.array([40.0, 30.0])
        mat_xy = s * (X @ R.T)[:, :2] + trans  # CMR's SfM: 1-based MATLAB pixels
        vis = (np.arange(15) % 4 != k).astype(float)
        parts = np.vstack((np.where(vis > 0, mat_xy.T, 0.0), vis))  # 3 x 15, zeros where invisible (as CUB)
        if iid == "Bird_0003_3":
            parts = parts[:2]  # malformed: 2 x 15
        mask = np.zeros((H, W), np.uint8)
        mask[10:50, 10:70] = 1
        images.append({"rel_path": rel, "mask": mask, "bbox": {"x1": 11.0, "y1": 11.0, "x2": 70.0, "y2": 50.0},
                       "parts": parts})
        annos.append({"rot": R, "scale": s, "trans": trans})
        expect[iid] = (R, s, trans, vis)
    scipy.io.savemat(str(data / "train_cub_cleaned.mat"),
                     {"images": TC._struct_array(images, ["rel_path", "mask", "bbox", "parts"])})
    scipy.io.savemat(str(sfm / "anno_train.mat"), {"sfm_anno": TC._struct_array(annos, ["rot", "scale", "trans"])})
    with caplog.at_level(logging.WARNING):
        col = load_collection(root)
    assert col.ids == ["Bird_0001_1", "Bird_0002_2", "Bird_0003_3"]
    assert sorted(col.keypoints) == ["Bird_0001_1", "Bird_0002_2"]
    assert "train_cub_cleaned.mat: images[2]: unusable parts" in caplog.text
    for iid, kp in col.keypoints.items():
        vis = expect[iid][3]
        assert kp.shape == (15, 3) and kp[:, 2].tolist() == vis.tolist()
        # the SfM camera, converted by the collection, projects the 3-D keypoints onto the converted parts
        proj = col.cameras[iid].project(X)[:, :2]
        np.testing.assert_allclose(kp[vis > 0, :2], proj[vis > 0], atol=1e-9)
        # the PCK box is CUB's annotated box, not the mask's: max(60, 40)
        assert E._box_size(col, iid, col.load(iid).mask) == pytest.approx(60.0)


# ----------------------------------------------------------------------------------------------------------------
# Synthetic collection: ground truth as the run, then rotated cameras
# ----------------------------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def synthetic(tmp_path_factory):
    root = tmp_path_factory.mktemp("kp")
    coll, run = root / "coll", root / "gt_run"
    syn.make_collection(coll, syn.SyntheticConfig(n=8, n_test=2, seed=3), sheet=False)
    (run / "instances").mkdir(parents=True)
    shutil.copy(coll / "cameras.json", run / "cameras.json")
    for p in (coll / "gt").glob("*.obj"):
        shutil.copy(p, run / "instances" / p.name)
    return {"coll": coll, "run": run, "root": root}


def test_synthetic_keypoints_are_projected_template_vertices(synthetic):
    from deformable.io import load_mesh

    coll = synthetic["coll"]
    meta = json.loads((coll / "meta.json").read_text())
    idx = np.asarray(meta["keypoints"]["vertices"])
    assert len(idx) == syn.N_KEYPOINTS == len(set(idx.tolist()))
    col = load_collection(coll)
    assert sorted(col.keypoints) == col.ids
    cams = col.cameras
    vis = []
    for i in col.ids:
        v, _ = load_mesh(coll / "gt" / f"{i}.obj")
        np.testing.assert_allclose(col.keypoints[i][:, :2], cams[i].project(v[idx])[:, :2], atol=1e-6)
        vis.append(col.keypoints[i][:, 2])
    vis = np.concatenate(vis)
    assert 0.3 < vis.mean() < 0.85  # a single view sees part of the bird, never all or nothing


def test_ground_truth_run_transfers_almost_perfectly(synthetic):
    r = E.evaluate_run(synthetic["run"], synthetic["coll"], progress=False, n_samples=300)
    k = r["keypoints"]
    # Every source keypoint is a visible vertex, and the front-most surface at its pixel is that vertex (up to
    # the generator's occlusion tolerance), so each transfer lands on the target's projected vertex: PCK is 1
    # here. What could cost a little is a keypoint on the silhouette whose front-most surface is a neighbouring
    # face within that tolerance (a transfer off by a fraction of a pixel) and OBJ rounding of the meshes.
    assert k["pck"] >= 0.97 and r["pck@0.1"] == k["pck"]
    # 56 ordered pairs; a pair seen from opposite sides may share no visible keypoint
    assert k["n_instances"] == 8 and 45 <= k["n_pairs"] <= 56 and k["n_keypoints"] > 100
    assert k["mean_error"] < 1e-3
    assert "PCK@0.1" in E.format_report(r)
    json.dumps(r)


def test_rotated_cameras_transfer_much_worse(synthetic):
    run = synthetic["root"] / "rotated_run"
    shutil.copytree(synthetic["run"], run)
    cams = json.loads((run / "cameras.json").read_text())
    rng = np.random.default_rng(0)
    for k, (i, c) in enumerate(sorted(cams.items())):
        axis = rng.normal(size=3)
        ang = math.radians(30.0 + 60.0 * k / max(1, len(cams) - 1))  # 30 to 90 degrees
        dR = quat_to_matrix(quat_from_axis_angle(axis / np.linalg.norm(axis), torch.tensor(ang, dtype=torch.float64))).numpy()
        c["R"] = (dR @ np.asarray(c["R"])).tolist()
    (run / "cameras.json").write_text(json.dumps(cams))
    good = E.evaluate_run(synthetic["run"], synthetic["coll"], progress=False, n_samples=300)["keypoints"]
    bad = E.evaluate_run(run, synthetic["coll"], progress=False, n_samples=300)["keypoints"]
    assert bad["n_keypoints"] == good["n_keypoints"]
    assert bad["pck"] < 0.6 * good["pck"]


def test_script_pck_alpha(synthetic, tmp_path, capsys):
    out = tmp_path / "m.json"
    main = TE._script_main()
    assert main([str(synthetic["run"]), str(synthetic["coll"]), "--quiet", "--samples", "200", "--pck-alpha", "0.05",
                 "--split", "train", "--out", str(out)]) == 0
    assert "PCK@0.05" in capsys.readouterr().out
    m = json.loads(out.read_text())
    assert m["keypoints"]["alpha"] == 0.05 and m["pck@0.05"] >= 0.97 and m["keypoints"]["n_instances"] == 6
