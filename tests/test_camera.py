import cv2
import numpy as np
import pytest

from common.camera import (Camera, load_calibration, matrix_to_rodrigues, rodrigues_to_matrix,
                           save_calibration)
from common.errors import FormatError
from common.rig import default_rig


def random_camera(rng, dist=True):
    K = np.array([[rng.uniform(200, 400), 0, rng.uniform(60, 70)],
                  [0, rng.uniform(200, 400), rng.uniform(55, 65)], [0, 0, 1]])
    d = rng.normal(0, [0.1, 0.05, 0.002, 0.002, 0.01]) if dist else np.zeros(5)
    return Camera("cam_x", (128, 120), K, d, rng.normal(0, 0.6, 3), rng.normal(0, 3, 3) + [0, 0, 60])


def test_projection_matches_cv2_project_points():
    rng = np.random.default_rng(0)
    for _ in range(10):
        cam = random_camera(rng)
        pts = rng.normal(0, 8, (50, 3))
        ours = cam.project(pts)
        ref, _ = cv2.projectPoints(pts, cam.rotation, cam.translation, cam.matrix, cam.distortions)
        np.testing.assert_allclose(ours, ref[:, 0, :], atol=1e-6)


def test_rodrigues_matches_cv2():
    rng = np.random.default_rng(1)
    for _ in range(20):
        r = rng.normal(0, 1.2, 3)
        R = rodrigues_to_matrix(r)
        np.testing.assert_allclose(R, cv2.Rodrigues(r)[0], atol=1e-9)
        np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-9)
    R = rodrigues_to_matrix(np.array([0, np.pi, 0]))  # the 180 degree corner case
    np.testing.assert_allclose(rodrigues_to_matrix(matrix_to_rodrigues(R)), R, atol=1e-6)


def test_seed_camera_model_and_look_at():
    cam = Camera.from_fov("c", (100, 80), 28.0)
    # a point on the edge of the field of view lands on the image edge
    x = np.tan(np.radians(14.0)) * 10
    u = cam.project(np.array([[x, 0, 10.0]]))[0, 0]
    assert np.isclose(u - cam.matrix[0, 2], 50.0)
    la = Camera.look_at("c", (128, 128), 28.0, eye=[30, 10, 50], target=[1, 2, 3], up=(0, 1, 0))
    np.testing.assert_allclose(la.project(np.array([[1.0, 2, 3]]))[0], [63.5, 63.5], atol=1e-9)
    # world +y shows upwards (smaller v)
    assert la.project(np.array([[1.0, 5, 3]]))[0, 1] < 63.5
    np.testing.assert_allclose(la.center_world, [30, 10, 50], atol=1e-9)


def test_default_rig_sees_the_hand():
    for n in (1, 3, 5, 8):
        cams = default_rig(n, (128, 128))
        assert len(cams) == n and len({c.name for c in cams}) == n
        for c in cams:
            uv = c.project(np.array([[0.0, 9.0, 0.0]]))[0]
            np.testing.assert_allclose(uv, [63.5, 63.5], atol=1e-6)


def test_calibration_round_trip(tmp_path):
    rng = np.random.default_rng(3)
    cams = [random_camera(rng) for _ in range(3)]
    for i, c in enumerate(cams):
        c.name = f"cam_{i}"
    save_calibration(tmp_path / "calibration.toml", cams)
    back = load_calibration(tmp_path / "calibration.toml")
    assert [c.name for c in back] == ["cam_0", "cam_1", "cam_2"]
    for a, b in zip(cams, back):
        np.testing.assert_allclose(a.project(np.ones((1, 3))), b.project(np.ones((1, 3))))
        assert a.size == b.size


@pytest.mark.parametrize("text, field", [
    ('[cam_0]\nname="cam_0"\nsize=[128,128]\nrotation=[0,0,0]\ntranslation=[0,0,1]\n', "cam_0.matrix"),
    ('[cam_0]\nsize=[128,-1]\nmatrix=[[1,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0,0]\ntranslation=[0,0,1]\n', "cam_0.size"),
    ('[cam_0]\nsize=[8,8]\nmatrix=[[1,0,0],[0,1,0],[0,0,1]]\nrotation=[0,0]\ntranslation=[0,0,1]\n', "cam_0.rotation"),
    # finite, but its angle overflows: no rotation matrix (a bit flip the protocol fuzz found)
    ('[cam_0]\nsize=[8,8]\nmatrix=[[1,0,0],[0,1,0],[0,0,1]]\nrotation=[-3.2e154,0,0]\ntranslation=[0,0,1]\n',
     "cam_0.rotation"),
    ('[cam_0]\nsize=[8,8]\nmatrix=[[1,0,0],[0,1,0],[0,0,1]]\ndistortions=[1,2]\nrotation=[0,0,0]\ntranslation=[0,0,1]\n', "cam_0.distortions"),
])
def test_calibration_errors_name_file_and_field(tmp_path, text, field):
    p = tmp_path / "calibration.toml"
    p.write_text(text)
    with pytest.raises(FormatError) as e:
        load_calibration(p)
    assert "calibration.toml" in str(e.value) and field in str(e.value)
