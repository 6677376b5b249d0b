"""deformable.transfer: points bound to a working mesh follow it (identity, rigid motions, surface points)."""
import numpy as np
import trimesh
from scipy.spatial.transform import Rotation

from deformable.template import icosphere
from deformable.transfer import bind_to_surface, face_frames, interpolate, transfer


def _setup(seed=0):
    v, f = icosphere(2)
    v = v * np.array([1.0, 1.6, 0.8])
    rng = np.random.default_rng(seed)
    # points off the surface on both sides, as a dense file mesh lies around its shrink-wrap
    pts = v[rng.integers(0, len(v), 300)] * rng.uniform(0.9, 1.1, (300, 1)) + rng.normal(0, 0.02, (300, 3))
    return v, f, pts


def test_face_frames_are_orthonormal_with_the_face_normal_last():
    v, f, _ = _setup()
    fr = face_frames(v, f)
    np.testing.assert_allclose(np.einsum("fij,fkj->fik", fr, fr), np.broadcast_to(np.eye(3), fr.shape), atol=1e-12)
    normals = trimesh.Trimesh(v, f, process=False).face_normals
    np.testing.assert_allclose(fr[:, 2], normals, atol=1e-9)


def test_unmoved_mesh_gives_the_points_back():
    v, f, pts = _setup()
    b = bind_to_surface(pts, v, f)
    assert len(b) == len(pts)
    np.testing.assert_allclose(transfer(b, v, f), pts, atol=1e-9)
    # the feet are the closest surface points
    closest, dist, _ = trimesh.proximity.closest_point(trimesh.Trimesh(v, f, process=False), pts)
    np.testing.assert_allclose(interpolate(b, v, f), closest, atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(b.offset, axis=1), dist, atol=1e-9)


def test_rigid_motion_of_the_mesh_moves_the_points_rigidly_in_a_batch():
    v, f, pts = _setup(1)
    b = bind_to_surface(pts, v, f)
    R = Rotation.from_euler("zyx", [[40, -20, 75], [-130, 10, 5]], degrees=True).as_matrix()
    t = np.array([[0.3, -1.0, 2.0], [0.0, 0.5, -0.2]])
    moved = np.einsum("bij,vj->bvi", R, v) + t[:, None]
    out = transfer(b, moved, f)
    assert out.shape == (2, len(pts), 3)
    np.testing.assert_allclose(out, np.einsum("bij,pj->bpi", R, pts) + t[:, None], atol=1e-9)


def test_points_on_the_surface_stay_on_the_deformed_surface():
    v, f, _ = _setup(2)
    rng = np.random.default_rng(3)
    w = rng.dirichlet(np.ones(3), 200)
    fid = rng.integers(0, len(f), 200)
    on = np.einsum("pk,pkc->pc", w, v[f[fid]])
    b = bind_to_surface(on, v, f)
    bent = v + 0.3 * np.stack((np.sin(2 * v[:, 2]), v[:, 0] ** 2, 0 * v[:, 0]), axis=1)
    np.testing.assert_allclose(transfer(b, bent, f), np.einsum("pk,pkc->pc", w, bent[f[fid]]), atol=1e-7)
    # they were bound with no offset, so only the barycentric feet carry them
    assert np.abs(b.offset).max() < 1e-9
