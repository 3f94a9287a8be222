"""Floor and up axis on synthetic rooms (floor at z = 0 by construction) turned into
arbitrary, y-up and tilted worlds; alignment puts the floor back at z = 0."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from scipy.spatial.transform import Rotation

from odinseg.data.gravity import align_up, scene_floor
from odinseg.data.scene import Scene
from odinseg.data.synthetic import SynthConfig, generate_scene
from odinseg.data.synthetic.sensor import SensorConfig
from odinseg.errors import InputError
from odinseg.geometry.cameras import Y_UP_TO_Z_UP


@pytest.fixture(scope="module")
def clean_room() -> Scene:
    return generate_scene(0, 7, SynthConfig(num_frames=8, height=60, width=80, sensor=SensorConfig.clean()))


@pytest.fixture(scope="module")
def noisy_room() -> Scene:
    return generate_scene(1, 7, SynthConfig(num_frames=8, height=60, width=80))


def rigid(rotation: np.ndarray, translation) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = translation
    return T


TURNS = [
    rigid(Rotation.random(random_state=0).as_matrix(), [1.0, -2.0, 3.0]),
    rigid(Rotation.random(random_state=5).as_matrix(), [0.0, 0.5, -7.0]),
    np.linalg.inv(Y_UP_TO_Z_UP),  # the same room in a y-up world (ARKit, OpenGL)
    rigid(Rotation.from_euler("x", 12, degrees=True).as_matrix(), [0.0, 0.0, 0.8]),  # tilted SLAM frame
]


@pytest.mark.parametrize("turn", range(len(TURNS)))
def test_floor_of_a_turned_room(clean_room, turn):
    T = TURNS[turn]
    floor = scene_floor(clean_room.transformed(torch.from_numpy(T)))
    true_up = T[:3, :3] @ [0.0, 0.0, 1.0]
    angle = np.degrees(np.arccos(np.clip(floor.up @ true_up, -1, 1)))
    assert angle < 0.05
    assert floor.height == pytest.approx(true_up @ T[:3, 3], abs=2e-3)  # floor z=0 moved by T
    assert floor.tilt_deg == pytest.approx(np.degrees(np.arccos(np.clip(true_up[2], -1, 1))), abs=0.05)


@pytest.mark.parametrize("turn", [0, 2])
def test_align_up_restores_the_floor(clean_room, turn):
    T = TURNS[turn]
    turned = clean_room.transformed(torch.from_numpy(T))
    aligned, floor, A = align_up(turned)
    total = A @ T  # original -> aligned: a rotation about z (heading free) at floor height 0
    np.testing.assert_allclose(total[:3, :3] @ [0, 0, 1.0], [0, 0, 1.0], atol=1e-3)
    assert abs(total[2, 3]) < 2e-3
    on_floor = clean_room.points[:, 2].abs() < 1e-4  # target points lying on the floor
    assert on_floor.sum() > 1000
    assert aligned.points[on_floor, 2].abs().max() < 5e-3
    np.testing.assert_allclose(aligned.points.double().numpy(),
                               clean_room.points.double().numpy() @ total[:3, :3].T + total[:3, 3],
                               atol=1e-4)


@pytest.mark.slow
def test_noisy_sensor_within_a_degree(noisy_room):
    T = TURNS[1]
    floor = scene_floor(noisy_room.transformed(torch.from_numpy(T)))
    true_up = T[:3, :3] @ [0.0, 0.0, 1.0]
    assert np.degrees(np.arccos(np.clip(floor.up @ true_up, -1, 1))) < 1.0
    assert floor.height == pytest.approx(true_up @ T[:3, 3], abs=0.03)
    assert "deg from +z" in floor.describe()


@pytest.mark.parametrize("pitch", [25.0, 45.0])
def test_a_tilted_prior(clean_room, pitch):
    """Cameras all pitched down with one heading give a prior ``pitch`` off the true up: at 25
    deg the mode search over the normals still finds the floor, at 45 deg it refuses."""
    from odinseg.geometry.gravity import estimate_floor
    from odinseg.geometry.normals import pixel_normals
    from odinseg.geometry.projection import unproject

    poses = clean_room.cam_to_world.double()
    xyz, valid = unproject(clean_room.depth, clean_room.intrinsics.double(), poses)
    normals = pixel_normals(xyz, valid, poses)
    tilted = np.eye(4)[None].repeat(3, 0)
    down = -np.array([0.0, np.sin(np.radians(pitch)), np.cos(np.radians(pitch))])  # camera y
    tilted[:, :3, 1] = down
    tilted[:, :3, 0] = [1.0, 0, 0]
    tilted[:, :3, 2] = np.cross(tilted[0, :3, 0], down)
    if pitch > 30:
        with pytest.raises(InputError, match="upward-facing"):
            estimate_floor(xyz[valid].numpy(), normals[valid].numpy(), tilted)
        return
    floor = estimate_floor(xyz[valid].numpy(), normals[valid].numpy(), tilted)
    assert np.degrees(np.arccos(np.clip(floor.up[2], -1, 1))) < 0.05
    assert abs(floor.height) < 2e-3


def test_cameras_without_a_common_up_are_refused():
    rotation = Rotation.random(random_state=3).as_matrix()
    poses = np.eye(4)[None].repeat(6, 0)
    poses[:, :3, :3] = rotation
    poses[1::2, :3, :3] = rotation @ np.diag([-1.0, -1.0, 1.0])  # half of them upside down
    scene = Scene(rgb=torch.zeros(6, 3, 8, 8, dtype=torch.uint8), depth=torch.ones(6, 8, 8),
                  intrinsics=torch.tensor([[8.0, 0, 3.5], [0, 8.0, 3.5], [0, 0, 1]]).repeat(6, 1, 1),
                  cam_to_world=torch.from_numpy(poses).float(), scene_id="spinning")
    with pytest.raises(InputError, match="spinning: the cameras' up directions disagree"):
        scene_floor(scene)


def test_no_floor_in_view_is_refused():
    # every camera looks straight at a wall 2 m ahead: nothing faces up
    pose = np.eye(4)
    pose[:3, :3] = [[1, 0, 0], [0, 0, -1], [0, 1, 0]]  # camera x right, y down (-z world), z forward (+y)
    scene = Scene(rgb=torch.zeros(2, 3, 16, 16, dtype=torch.uint8), depth=torch.full((2, 16, 16), 2.0),
                  intrinsics=torch.tensor([[16.0, 0, 7.5], [0, 16.0, 7.5], [0, 0, 1]]).repeat(2, 1, 1),
                  cam_to_world=torch.from_numpy(np.stack([pose, pose])).float(), scene_id="wall")
    with pytest.raises(InputError, match="wall: only 0 upward-facing points"):
        scene_floor(scene)
