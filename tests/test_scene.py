import json

import numpy as np
import pytest
import trimesh

from conftest import write_mesh
from magijax.metrics import surface_samples
from magijax.scene import (BUNDLED_DIR, bundled_scenes, clear_of_geometry, detect_kind, load_scene,
                           make_intersector)

CPU_SCENES = ["castle_60m", "arch_bridge_5span", "castle_walls_250m", "bullring_arena", "vizdoom_my_way_home",
              "gothic_cathedral", "hallgrimskirkja", "arras_belfry", "freedoom2_map01", "openarena_oa_dm4",
              "highrise_block", "tv_tower_130m"]
INDOOR = {"vizdoom_my_way_home", "freedoom2_map01", "openarena_oa_dm4"}


def test_bundled_list_and_sources():
    assert bundled_scenes() == sorted(CPU_SCENES)
    assert (BUNDLED_DIR / "SOURCES.md").is_file()


@pytest.mark.parametrize("name", CPU_SCENES)
def test_each_bundled_scene_loads(name):
    s = load_scene(name)
    lo, hi = s.mesh.bounds
    np.testing.assert_allclose(s.scene_box, [lo, hi])
    assert s.scale == pytest.approx(np.mean(hi - lo))
    assert s.kind == ("indoor" if name in INDOOR else "outdoor")
    assert s.settings_source == "derived"
    assert s.start_indices.shape == (5, 5)
    assert np.all(s.start_indices[:, :3] < np.array(s.grid_shape)) and np.all(s.start_indices >= 0)
    c2w = s.start_c2w
    pos = c2w[:, :3, 3]
    assert np.all((pos >= s.camera_box[0]) & (pos <= s.camera_box[1]))
    assert np.all(pos[:, 2] >= s.scene_box[0, 2] + s.ground_clearance - 1e-4)
    # start poses are clear of the true surface by the clearance (against dense surface samples)
    samples = surface_samples(s, 50_000, seed=1)
    dist = np.linalg.norm(samples[None] - pos[:, None], axis=-1).min(axis=1)
    assert dist.min() >= s.ground_clearance * 0.9
    if s.kind == "outdoor":  # the camera may fly around the whole scene
        assert np.all(s.camera_box[0, :2] < s.scene_box[0, :2]) and np.all(s.camera_box[1] > s.scene_box[1])
    else:
        assert np.all(s.camera_box[0] > s.scene_box[0]) and np.all(s.camera_box[1] < s.scene_box[1])


def test_same_seed_same_starts_and_other_seed_differs():
    a, b, c = load_scene("castle_60m", seed=0), load_scene("castle_60m", seed=0), load_scene("castle_60m", seed=7)
    np.testing.assert_array_equal(a.start_indices, b.start_indices)
    assert not np.array_equal(a.start_indices, c.start_indices)


def room(size=10.0, inward=True) -> trimesh.Trimesh:
    m = trimesh.creation.box(extents=[size, size, size / 2])
    m.apply_translation([0, 0, size / 4])
    # flip the winding by hand (trimesh's invert() leaves cached face normals stale)
    return trimesh.Trimesh(m.vertices, m.faces[:, ::-1] if inward else m.faces)


def test_kind_detection_on_procedural_rooms():
    inward, outward = room(inward=True), room(inward=False)
    assert detect_kind(inward, make_intersector(inward)) == "indoor"
    assert detect_kind(outward, make_intersector(outward)) == "outdoor"
    # inside the room is free for an indoor scene; inside a closed solid is not free outdoors
    pts = np.array([[0.0, 0.0, 2.5], [4.9, 0.0, 2.5], [20.0, 0.0, 2.5]])
    free_in = clear_of_geometry((inward, make_intersector(inward), "indoor"), pts, 0.5)
    free_out = clear_of_geometry((outward, make_intersector(outward), "outdoor"), pts, 0.5)
    assert free_in.tolist() == [True, False, False] and free_out.tolist() == [False, False, True]


@pytest.mark.parametrize("suffix", [".ply", ".obj", ".off", ".stl", ".glb"])
def test_any_mesh_format(tmp_path, suffix):
    mesh = trimesh.creation.box(extents=[4.0, 6.0, 2.0])
    mesh.apply_translation([0, 0, 1.0])
    s = load_scene(write_mesh(tmp_path, mesh, "box", suffix))
    np.testing.assert_allclose(s.scene_box, [[-2, -3, 0], [2, 3, 2]], atol=1e-6)
    assert s.name == "box" and s.kind == "outdoor" and len(s.mesh.faces) == 12


def test_json_settings_are_used(tmp_path):
    settings = {"kind": "outdoor", "scene_box": {"min": [-2, -3, 0], "max": [2, 3, 2]},
                "camera_box": {"min": [-6, -6, 0.5], "max": [6, 6, 5]}, "pose_grid": [4, 4, 3],
                "start_poses": [[0, 0, 1, 2, 3], [3, 3, 2, 1, 9]], "ground_clearance": 0.5}
    mesh = trimesh.creation.box(extents=[4.0, 6.0, 2.0])
    mesh.apply_translation([0, 0, 1.0])
    s = load_scene(write_mesh(tmp_path, mesh, "boxy", settings=settings))
    assert s.settings_source == "json" and s.grid_shape == (4, 4, 3)
    np.testing.assert_allclose(s.camera_box, [[-6, -6, 0.5], [6, 6, 5]])
    np.testing.assert_array_equal(s.start_indices, settings["start_poses"])
    # cell centres: (index + 0.5) * cell over the camera box; pose angles from the grid
    np.testing.assert_allclose(s.start_c2w[0, :3, 3], [-6 + 1.5, -6 + 1.5, 0.5 + 1.5 * 4.5 / 3])
    fwd = s.start_c2w[1, :3, 2]  # elevation index 1 = -30 deg, azimuth index 9 = 324 deg
    e, a = np.radians(-30.0), np.radians(324.0)
    np.testing.assert_allclose(fwd, [np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)], atol=1e-6)


def test_macarons_settings_layout_is_converted_from_y_up(tmp_path):
    settings = {"scene": {"grid_l": 5, "grid_w": 3, "grid_h": 5, "x_min": [-5.0, -1.0, -4.0],
                          "x_max": [5.0, 2.0, 4.0]},
                "camera": {"pose_l": 7, "pose_w": 4, "pose_h": 7, "pose_n_theta": 5, "pose_n_azim": 10,
                           "x_min": [-7.0, 0.0, -7.0], "x_max": [7.0, 4.0, 7.0],
                           "start_positions": [[2, 1, 6, 1, 4], [4, 0, 4, 2, 3]]}}
    folder = tmp_path / "colosseum"
    folder.mkdir()
    mesh = trimesh.creation.box(extents=[2.0, 2.0, 2.0])  # Y-up: 2 m tall along y, clear of both starts
    mesh.apply_translation([0.0, 0.0, 1.0])
    mesh.export(folder / "mesh.ply")
    (folder / "settings.json").write_text(json.dumps(settings))
    s = load_scene(folder)
    assert s.settings_source == "macarons"
    # (x, y, z)_Y-up -> (x, -z, y)_Z-up
    np.testing.assert_allclose(s.mesh.bounds, [[-1, -2, -1], [1, 0, 1]], atol=1e-6)
    np.testing.assert_allclose(s.scene_box, [[-5, -4, -1], [5, 4, 2]])
    np.testing.assert_allclose(s.camera_box, [[-7, -7, 0], [7, 7, 4]])
    assert s.grid_shape == (7, 7, 4)
    np.testing.assert_array_equal(s.start_indices, [[2, 0, 1, 1, 4], [4, 2, 0, 2, 3]])
    # found by name through a scenes folder as well
    t = load_scene("colosseum", scenes_dir=tmp_path)
    np.testing.assert_array_equal(t.start_indices, s.start_indices)


def test_scenes_dir_and_environment(tmp_path, monkeypatch):
    write_mesh(tmp_path, room(inward=False), "my_block")
    assert load_scene("my_block", scenes_dir=tmp_path).name == "my_block"
    monkeypatch.setenv("MAGIJAX_SCENES", str(tmp_path))
    assert load_scene("my_block").path == tmp_path / "my_block.ply"


def test_clear_errors(tmp_path):
    missing = tmp_path / "nope.ply"
    with pytest.raises(FileNotFoundError, match="nope.ply"):
        load_scene(missing)
    with pytest.raises(ValueError, match="unknown scene 'no_such_scene'.*castle_60m"):
        load_scene("no_such_scene")
    empty = tmp_path / "empty.ply"
    empty.write_text("ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n"
                     "property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n")
    with pytest.raises(ValueError, match="empty.ply"):
        load_scene(empty)
    garbage = tmp_path / "garbage.obj"
    garbage.write_bytes(b"\x00\xff\x13 not a mesh \x00" * 50)
    with pytest.raises(ValueError, match="garbage.obj"):
        load_scene(garbage)
    bad_json = write_mesh(tmp_path, room(inward=False), "badjson")
    (tmp_path / "badjson.json").write_text("{not json")
    with pytest.raises(ValueError, match="badjson.json"):
        load_scene(bad_json)
    (tmp_path / "badjson.json").write_text(json.dumps({"camera_box": {"min": [0, 0, 0], "max": [0, 1, 1]}}))
    with pytest.raises(ValueError, match="camera_box"):
        load_scene(bad_json)
