"""Bad input at every boundary gets a one-line error naming it (or, where it can be fixed, a warning and the
fix); outputs are never lost or mixed; resumes know their settings. One test per class of bad input
(docs/foundation.md, "Bad input")."""

import json
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import trimesh

from conftest import write_mesh
from magijax import Camera, Gaussians, beam_search, capture_depth, drone_grid, load_scene, mark_observed, render
from magijax.cli import main
from magijax.config import resolve
from magijax.report import check_out, staged_folder, write_point_cloud
from magijax.scene import SceneWarning

POSE = np.eye(4, dtype=np.float32)


def cube(size=10.0):
    m = trimesh.creation.box(extents=(size, size, size))
    m.apply_translation((0, 0, size / 2))
    return m


def one_line_error(capsys, argv) -> str:
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("magijax: error: ") and err.count("\n") == 1 and "Traceback" not in err, err
    return err


# ------------------------------------------------------------------------------- CLI and ExploreConfig


@pytest.mark.parametrize("flags, says", [
    (["--nf", "0"], "replan_every must be >= 1"),
    (["--nf", "4", "--nd", "3"], "must not exceed horizon"),
    (["--nb", "0"], "n_beams must be >= 1"),
    (["--seed", "-1"], "seed must lie in [0, 2^31)"),
    (["--steps", "0"], "steps must be >= 1"),
    (["--start", "9"], "start must lie in [0, 5)"),
    (["--fog", "0.9"], "fog must lie in [0, 0.5]"),
    (["--n-proxies", "100000000"], "n_proxies = 100000000 is above the cap"),
    (["--plan-height", "4096", "--plan-width", "4096"], "above the cap of"),
    (["--wheel-forward", "nan"], "wheel_forward must be a finite number"),
])
def test_cli_values_are_refused_with_one_line(capsys, tmp_path, flags, says):
    err = one_line_error(capsys, ["explore", "--scene", "arch_bridge_5span", "--preset", "tiny", "--policy",
                                  "random", "--quiet", "--out", str(tmp_path / "o"), *flags])
    assert says in err
    assert not (tmp_path / "o").exists()  # refused before anything was written


def test_explore_config_fields_are_checked():
    for bad, says in [(dict(horizon=3, replan_every=5), "must not exceed"), (dict(n_beams=1.5), "n_beams must be int"),
                      (dict(occupancy="magic"), "occupancy must be one of"), (dict(tolerance_radii=-1.0), ">= 0"),
                      (dict(fov_y_deg=180.0), "fov_y_deg"), (dict(n_beams=300), "above the cap"),
                      (dict(along_moves=-1), "along_moves must be >= 0"),
                      (dict(along_moves=4, occupancy="carving"), "along_moves asks the learned")]:
        with pytest.raises(ValueError, match=says):
            resolve("tiny", **bad)
    with pytest.raises(ValueError, match="unknown explore settings.*n_beamz"):
        resolve("tiny", n_beamz=3)


# ------------------------------------------------------------------------------------- settings JSON


@pytest.mark.parametrize("settings, says", [
    ({"pose_gird": [3, 3, 3]}, "unknown field 'pose_gird' \\(did you mean 'pose_grid'\\?\\)"),
    ({"pose_grid": ["a", 3, 3]}, "pose_grid must be 3 integers"),
    ({"pose_grid": [3.5, 3, 3]}, "pose_grid must be 3 integers"),
    ({"start_poses": [[0, 0, 0, 2]]}, "start_poses must be a list of"),
    ({"ground_clearance": "1"}, "ground_clearance must be a finite number"),
    ({"kind": "outdor"}, "kind must be 'outdoor' or 'indoor'"),
    ({"pose_grid": [1000, 1000, 100]}, "100000000 positions, more than the 32768"),
    ({"camera_box": {"min": [float("nan"), 0, 1], "max": [1, 1, 2]}}, "camera_box .* is invalid"),
    ({"scene_box": {"min": [0, 0, 0], "max": [0, 1, 1]}}, "scene_box .* is invalid"),
    ({"camera_box": {"min": [1000, 1000, 1], "max": [1010, 1010, 10]}}, "farther than one scene size"),
    ({"pose_grid": [3, 3, 3], "camera_box": {"min": [-10, -10, 0.5], "max": [10, 10, 20]},
      "start_poses": [[1, 1, 0, 2, 0]]}, "start_poses \\[\\[1, 1, 0, 2, 0\\]\\] .* inside or within"),
])
def test_settings_json_is_checked_field_by_field(tmp_path, settings, says):
    path = write_mesh(tmp_path, cube(), "cube", settings=settings)
    with pytest.raises(ValueError, match=says) as e:
        load_scene(path)
    assert "cube.json" in str(e.value) and "\n" not in str(e.value)


def test_macarons_boxes_must_be_finite_and_non_empty(tmp_path):
    folder = tmp_path / "mac"
    folder.mkdir()
    cube().export(folder / "mesh.ply")
    cam = {"x_min": [-9, 0, -9], "x_max": [9, 9, 9], "pose_l": 2, "pose_w": 2, "pose_h": 2,
           "start_positions": [[0, 0, 0, 2, 0]]}
    for sc in ({"x_min": [-5, 0, -5], "x_max": [5, float("nan"), 5]}, {"x_min": [-5, 0, -5], "x_max": [5, 0, 5]}):
        (folder / "settings.json").write_text(json.dumps({"scene": sc, "camera": cam}))
        with pytest.raises(ValueError, match="settings.json .*Macarons.*scene x_min / x_max .* invalid"):
            load_scene(folder)


# -------------------------------------------------------------------------------------------- meshes


def test_degenerate_mesh_is_refused(tmp_path):
    flat = trimesh.Trimesh([[0, 0, 0], [1, 0, 0], [2, 0, 0]], [[0, 1, 2]], process=False)
    with pytest.raises(ValueError, match="flat.ply is degenerate"):
        load_scene(write_mesh(tmp_path, flat, "flat"))


def test_far_from_origin_mesh_is_recentred_with_a_warning(tmp_path):
    near = load_scene(write_mesh(tmp_path, cube(), "near"))
    far_mesh = cube()
    far_mesh.apply_translation((1e6, -2e6, 300.0))
    with pytest.warns(SceneWarning, match="far from the origin.*recentred"):
        far = load_scene(write_mesh(tmp_path, far_mesh, "far"))
    np.testing.assert_allclose(far.settings["offset"], [1e6, -2e6, 300.0])
    np.testing.assert_allclose(far.mesh.bounds, near.mesh.bounds, atol=1e-6)
    np.testing.assert_array_equal(far.start_indices, near.start_indices)
    # given boxes move with the mesh
    s = {"camera_box": {"min": [1e6 - 9, -2e6 - 9, 300.5], "max": [1e6 + 9, -2e6 + 9, 320]}}
    with pytest.warns(SceneWarning):
        boxed = load_scene(write_mesh(tmp_path, far_mesh, "boxed", settings=s))
    np.testing.assert_allclose(boxed.camera_box, [[-9, -9, 0.5], [9, 9, 20]], atol=1e-6)


def test_inverted_normals_are_not_trusted_blindly(tmp_path):
    """A thin slab with inverted normals looks indoor from outside, but no cell of its 'room' is clear: it is
    taken for an outdoor object, with a warning, and loads like the slab with correct normals."""
    slab = trimesh.creation.box(extents=(20, 20, 0.4))
    slab.apply_translation((0, 0, 0.2))
    right = load_scene(write_mesh(tmp_path, slab, "slab"))
    inv = slab.copy()
    inv.invert()
    with pytest.warns(SceneWarning, match="inverted normals"):
        s = load_scene(write_mesh(tmp_path, inv, "inv"))
    assert right.kind == s.kind == "outdoor"
    np.testing.assert_array_equal(s.start_indices, right.start_indices)
    # a given kind is obeyed, and its failure says what to do
    (tmp_path / "inv.json").write_text(json.dumps({"kind": "indoor"}))
    with pytest.raises(ValueError, match='set "kind": "outdoor"'):
        load_scene(tmp_path / "inv.ply")


# --------------------------------------------------------------------------------- poses and Gaussians


def gaussians(**change):
    g = dict(means=np.array([[0.0, 0.0, 5.0], [1.0, 0.0, 6.0]], np.float32), radii=np.array([0.5, 0.5], np.float32),
             opacity=np.array([0.9, 0.8], np.float32), novelty=np.ones(2, np.float32))
    g.update(change)
    return Gaussians(**{k: jnp.asarray(v) for k, v in g.items()})


def test_poses_must_be_finite_rigid_4x4():
    cam = Camera.from_fov(12, 16, 60.0)
    g = gaussians()
    nan, singular, sheared, scaled = POSE.copy(), POSE.copy(), POSE.copy(), POSE.copy()
    nan[0, 3] = np.nan
    singular[:3, :3] = 0.0
    sheared[0, 1] = 0.3
    scaled[:3, :3] *= 2.0
    for bad, says in [(nan, "NaN"), (singular, "not a rigid"), (sheared, "not a rigid"), (scaled, "not a rigid"),
                      (-POSE, "not a rigid"), (POSE[:3, :3], "shape \\[4, 4\\], got shape \\[3, 3\\]"),
                      (np.stack([POSE, POSE]), "got shape \\[2, 4, 4\\]")]:
        with pytest.raises(ValueError, match=f"render's c2w .*{says}|render's c2w holds {says}"):
            render(g, cam, bad)
    with pytest.raises(ValueError, match="mark_observed's c2w is not a rigid"):
        mark_observed(g, cam, sheared, jnp.zeros((12, 16)), 0.1)
    # a rigid pose renders, and inside jit (traced poses) nothing is checked on the host
    r = render(g, cam, POSE)
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda c: render(g, cam, c).alpha)(POSE)), np.asarray(r.alpha))


def test_capture_depth_refuses_non_rigid_poses(tmp_path):
    scene = load_scene(write_mesh(tmp_path, cube(), "cube"))
    bad = scene.start_c2w.copy()
    bad[1, :3, :3] *= 1.5
    with pytest.raises(ValueError, match="c2w is not a rigid"):
        capture_depth(scene, Camera.from_fov(8, 8, 60.0), bad)


def test_beam_search_start_must_be_a_state():
    space = drone_grid(np.zeros(3), np.full(3, 10.0), shape=(3, 3, 3))
    for start, says in [(POSE, "an array of shape \\[4, 4\\]: a c2w is not a state"),
                        (np.array([1, 1, 1, 2, 0]), "an array of shape \\[5\\]"), ((1, 1, 1, 2, 0), "an array of shape \\[5\\]")]:
        with pytest.raises(ValueError, match="start must be a pose state of the space \\(space.state\\(...\\)\\), got " + says):
            beam_search(gaussians(), Camera.from_fov(12, 16, 60.0), start, space, 2, 2, d_th=5.0, tolerance=0.1)


@pytest.mark.parametrize("field, value, says", [
    ("opacity", [np.nan, 0.5], "opacity holds NaN"), ("opacity", [1.5, 0.5], "opacity must lie in \\[0, 1\\]"),
    ("radii", [-0.1, 0.5], "radii must be >= 0"), ("novelty", [0.5, -0.5], "novelty must lie in \\[0, 1\\]"),
    ("means", [[0, 0, np.inf], [1, 0, 6]], "means holds NaN or inf"),
])
def test_gaussians_values_are_checked_at_the_api(field, value, says):
    g = gaussians(**{field: np.asarray(value, np.float32)})
    with pytest.raises(ValueError, match=f"render's Gaussians.{says}"):
        render(g, Camera.from_fov(12, 16, 60.0), POSE)
    space = drone_grid(np.zeros(3), np.full(3, 10.0), shape=(3, 3, 3))
    with pytest.raises(ValueError, match=f"beam_search's Gaussians.{says}"):
        beam_search(g, Camera.from_fov(12, 16, 60.0), space.state((1, 1, 1, 2, 0)), space, 2, 2, d_th=5.0,
                    tolerance=0.1)
    if field != "means":
        with pytest.raises(ValueError, match={"opacity": "occupancy"}.get(field, field)):
            Gaussians.from_proxies(np.asarray(gaussians().means), radii=np.asarray(g.radii),
                                   occupancy=np.asarray(g.opacity), novelty=np.asarray(g.novelty))


def test_checkpoint_with_nan_weights_is_refused(tmp_path):
    from magijax.occupancy import model as M
    from test_occupancy_model import TINY

    _, abstract = M.abstract_model(TINY)  # shapes only: no model is built
    pure = jax.tree_util.tree_map(lambda a: np.full(a.shape, 0.1, a.dtype), abstract.to_pure_dict())
    M.save_checkpoint(tmp_path / "good", TINY, pure)
    M.load_checkpoint(tmp_path / "good")  # loads
    leaves, treedef = jax.tree_util.tree_flatten(pure)
    leaves[0] = np.full(leaves[0].shape, np.nan, leaves[0].dtype)
    M.save_checkpoint(tmp_path / "bad", TINY, jax.tree_util.tree_unflatten(treedef, leaves))
    with pytest.raises(ValueError, match="bad.msgpack hold NaN or inf"):
        M.load_checkpoint(tmp_path / "bad")


# ------------------------------------------------------------------------------------------- outputs


def test_out_is_checked_before_any_work(capsys, tmp_path):
    afile = tmp_path / "afile"
    afile.write_text("x")
    err = one_line_error(capsys, ["explore", "--scene", "arch_bridge_5span", "--preset", "tiny", "--quiet",
                                  "--out", str(afile)])
    assert "is a file" in err
    err = one_line_error(capsys, ["capture", "--scene", "arch_bridge_5span", "--out", str(afile / "sub")])
    assert "is not writable" in err
    assert check_out(tmp_path / "new" / "deeper") == tmp_path / "new" / "deeper"


def test_staged_folder_replaces_whole_or_not_at_all(tmp_path):
    out = tmp_path / "out"
    with staged_folder(out) as tmp:
        (tmp / "a.txt").write_text("first")
        (tmp / "old_only.txt").write_text("first")
    with pytest.raises(KeyboardInterrupt):
        with staged_folder(out) as tmp:
            (tmp / "a.txt").write_text("second")
            raise KeyboardInterrupt  # killed while writing: out is as it was
    assert sorted(p.name for p in out.iterdir()) == ["a.txt", "old_only.txt"] and (out / "a.txt").read_text() == "first"
    with staged_folder(out) as tmp:
        (tmp / "a.txt").write_text("third")
    assert [p.name for p in out.iterdir()] == ["a.txt"] and (out / "a.txt").read_text() == "third"
    assert [p.name for p in tmp_path.iterdir()] == ["out"]  # no temporary folder left


def test_empty_point_cloud_is_a_valid_ply(tmp_path):
    write_point_cloud(tmp_path / "e.ply", np.zeros((0, 3)))
    header = (tmp_path / "e.ply").read_text()
    assert header.startswith("ply\n") and "element vertex 0\n" in header and header.endswith("end_header\n")
    write_point_cloud(tmp_path / "p.ply", np.array([[1.0, 2.0, 3.0]]))
    np.testing.assert_allclose(trimesh.load(tmp_path / "p.ply").vertices, [[1, 2, 3]])


def test_a_scene_where_nothing_is_hit_gives_empty_outputs_and_a_warning(tmp_path):
    box = trimesh.creation.box(extents=(2, 2, 2))
    box.apply_translation((0, 0, 1))
    settings = {"kind": "outdoor", "camera_box": {"min": [3, -1, 0.5], "max": [4, 1, 2]}, "pose_grid": [1, 1, 1],
                "start_poses": [[0, 0, 0, 2, 0]]}  # one cell, facing +x: away from the box
    path = write_mesh(tmp_path, box, "away", settings=settings)
    out = tmp_path / "o"
    with pytest.warns(SceneWarning, match="away: no view of the episode hit the mesh"):
        assert main(["explore", "--scene", str(path), "--preset", "tiny", "--policy", "random", "--steps", "1",
                     "--occupancy", "carving", "--quiet", "--out", str(out)]) == 0
    m = json.loads((out / "metrics.json").read_text())
    assert m["coverage"] == [0.0, 0.0] and m["final_coverage"] == 0.0
    assert "element vertex 0" in (out / "reconstruction.ply").read_text()
    assert (out / "coverage.png").stat().st_size > 0 and (out / "trajectory.png").stat().st_size > 0
    with pytest.warns(SceneWarning, match="away: no start view hit the mesh"):
        assert main(["capture", "--scene", str(path), "--height", "8", "--width", "8", "--samples", "100",
                     "--out", str(tmp_path / "cap")]) == 0
    assert "element vertex 0" in (tmp_path / "cap" / "reconstruction.ply").read_text()


# --------------------------------------------------------------------------------- settings-aware resume


def test_a_resume_reruns_only_what_other_settings_or_code_made_and_says_why(tmp_path, monkeypatch):
    """The bug this guards against: a resume into a folder holding results of other settings said "0 episodes to
    run" and reported the old results as the new ones."""
    from magijax import grid

    spec = [dict(scene="arch_bridge_5span", policy="random", seed=0)]
    job = grid.resolve_jobs(spec, 3, "tiny")[0]
    assert job["decided"]["code"] == grid.code_version() and job["decided"]["steps"] == 3
    fake = {"fingerprint": job["fingerprint"], "decided": job["decided"], "auc": 0.5}
    grid.write_atomic(tmp_path / grid.RESULTS / job["name"], json.dumps(fake))
    assert grid.load_records(tmp_path, [job]) == [fake]  # the same episode: kept
    for other, why in [(dict(steps=4), "other steps than a result there"),
                       (dict(preset="paper"), "other config.horizon, config.n_beams, config.n_proxies ... "
                                              "than a result there"),
                       (dict(seed=1), "new")]:
        j = grid.resolve_jobs([dict(spec[0], seed=other.get("seed", 0))], other.get("steps", 3),
                              other.get("preset", "tiny"))[0]
        assert grid.load_records(tmp_path, [j]) == [None] and grid.rerun_reasons(tmp_path, [j]) == {why: 1}
    from magijax import version

    monkeypatch.setattr(version, "_CODE_VERSION", ["0.1.0+another"])  # an edited package
    j = grid.resolve_jobs(spec, 3, "tiny")[0]
    assert j["fingerprint"] != job["fingerprint"] and grid.load_records(tmp_path, [j]) == [None]
    assert grid.rerun_reasons(tmp_path, [j]) == {"changed code version": 1}


def test_two_drivers_on_one_grid_folder_are_refused(tmp_path):
    from magijax.grid import _driver_lock

    with _driver_lock(tmp_path):
        with pytest.raises(ValueError, match="another grid driver .* is running on"):
            with _driver_lock(tmp_path):
                pass
    with _driver_lock(tmp_path):  # released
        pass


def test_ctrl_c_in_explore_ends_with_one_line(capsys, tmp_path, monkeypatch):
    import sys

    def interrupted(*args, **kwargs):
        raise KeyboardInterrupt

    monkeypatch.setattr(sys.modules["magijax.explore"], "explore", interrupted)
    out = tmp_path / "o"
    assert main(["explore", "--scene", "arch_bridge_5span", "--preset", "tiny", "--quiet", "--out", str(out)]) == 130
    err = capsys.readouterr().err
    assert err == "magijax: interrupted; the output folder was left as it was\n" and not out.exists()


def test_the_fingerprint_follows_the_settings_file_load_scene_reads(tmp_path):
    """magijax layout (<stem>.json) and Macarons layout (settings.json in the scene's folder): an edit of the
    settings file is another scene file, and a resume says so."""
    from magijax import grid

    write_mesh(tmp_path, cube(), "c", settings={"pose_grid": [5, 5, 3]})
    folder = tmp_path / "mac"
    folder.mkdir()
    cube().export(folder / "mesh.ply")
    mac = {"scene": {"x_min": [-5, 0, -5], "x_max": [5, 10, 5]},
           "camera": {"x_min": [-9, 1, -9], "x_max": [9, 14, 9], "pose_l": 3, "pose_w": 3, "pose_h": 3,
                      "start_positions": [[0, 0, 0, 2, 0]]}}
    (folder / "settings.json").write_text(json.dumps(mac))
    for scene, edit in [(str(tmp_path / "c.ply"), lambda: (tmp_path / "c.json").write_text('{"pose_grid": [6, 5, 3]}')),
                        (str(folder), lambda: (folder / "settings.json").write_text(
                            json.dumps({**mac, "camera": {**mac["camera"], "start_positions": [[2, 0, 2, 2, 5]]}})))]:
        spec = [dict(scene=scene, policy="random", seed=0, start=0)]
        job = grid.resolve_jobs(spec, 3, "tiny")[0]
        grid.write_atomic(tmp_path / "g" / grid.RESULTS / job["name"],
                          json.dumps({"fingerprint": job["fingerprint"], "decided": job["decided"]}))
        edit()
        again = grid.resolve_jobs(spec, 3, "tiny")[0]
        assert again["fingerprint"] != job["fingerprint"]
        assert grid.rerun_reasons(tmp_path / "g", [again]) == {"changed scene file": 1}


def test_grid_flags_and_out_are_checked_with_one_line(capsys, tmp_path):
    specs = tmp_path / "grid.json"
    specs.write_text(json.dumps([dict(scene="arch_bridge_5span", policy="random", seed=0)]))
    afile = tmp_path / "afile"
    afile.write_text("x")
    base = ["grid", "--specs", str(specs), "--preset", "tiny", "--steps", "2"]
    assert "--out " + str(afile) + " is a file" in one_line_error(capsys, base + ["--out", str(afile)])
    assert "--steps must be >= 1, got 0" in one_line_error(capsys, base[:-1] + ["0", "--out", str(tmp_path / "g")])
    for flag in ("--workers", "--batch-size"):  # argparse types: its usage line and one error line, exit 2
        with pytest.raises(SystemExit) as e:
            main(base + ["--out", str(tmp_path / "g"), flag, "0"])
        assert e.value.code == 2
        assert f"argument {flag}: expected an integer >= 1, got 0" in capsys.readouterr().err
    assert not (tmp_path / "g").exists()


def test_out_never_replaces_a_folder_that_is_not_an_earlier_output(capsys, tmp_path, monkeypatch):
    mine = tmp_path / "results"
    (mine / "earlier_run").mkdir(parents=True)
    (mine / "notes.txt").write_text("keep me")
    argv = ["capture", "--scene", "arch_bridge_5span", "--height", "8", "--width", "8", "--samples", "100"]
    assert "holds files that are not an earlier output" in one_line_error(capsys, argv + ["--out", str(mine)])
    assert (mine / "notes.txt").read_text() == "keep me" and (mine / "earlier_run").is_dir()
    monkeypatch.chdir(mine)
    assert "is the current folder or holds it" in one_line_error(capsys, argv + ["--out", "."])
    assert "is the current folder or holds it" in one_line_error(capsys, argv + ["--out", ".."])
    # an earlier output is replaced whole; a partial folder a killed run left is cleaned up
    out = tmp_path / "cap"
    (tmp_path / ".cap.partial-999999999").mkdir()
    assert main(argv + ["--out", str(out)]) == 0
    (out / "stale_extra.png").write_text("from another run")
    assert main(argv + ["--out", str(out)]) == 0
    assert not (out / "stale_extra.png").exists() and (out / "metrics.json").is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cap", "results"]


def test_settings_json_conveniences_and_the_recorded_offset_load_back(tmp_path):
    """null means "derive it", integral floats and one flat start pose are accepted, description / comment are
    free text; the settings a recentred scene records load back to the same scene, with no second shift."""
    plain = load_scene(write_mesh(tmp_path, cube(), "plain"))
    s = load_scene(write_mesh(tmp_path, cube(), "lenient", settings={
        "kind": None, "pose_grid": [float(v) for v in plain.grid_shape], "start_poses": plain.start_indices[0].tolist(),
        "description": "a cube", "comment": "test"}))
    assert s.kind == plain.kind and s.grid_shape == plain.grid_shape
    np.testing.assert_array_equal(s.start_indices, plain.start_indices[:1])
    far_mesh = cube()
    far_mesh.apply_translation((5e5, 5e5, 0.0))
    with pytest.warns(SceneWarning):
        far = load_scene(write_mesh(tmp_path, far_mesh, "far"))
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second recentring
        back = load_scene(write_mesh(tmp_path, far_mesh, "far_again", settings=far.settings))
    np.testing.assert_allclose(back.camera_box, far.camera_box)
    np.testing.assert_allclose(back.mesh.bounds, far.mesh.bounds)
    np.testing.assert_array_equal(back.start_indices, far.start_indices)
    assert back.settings == far.settings
