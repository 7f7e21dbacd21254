"""Occupancy training: offline steps reduce the loss, the online carving step, metrics, resumable state."""

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from magijax.occupancy import data as D
from magijax.occupancy import train as T
from magijax.occupancy.mapping import MapState, init_map
from magijax.occupancy.model import init_model
from test_occupancy_model import TINY

DCFG = D.DataConfig(capacity=1024, history=8, points_per_view=128, n_queries=256, min_views=2, max_views=4,
                    global_points=TINY.global_points, local_k=TINY.local_k, local_scales=TINY.local_scales,
                    downsample=TINY.downsample)


@pytest.fixture(scope="module")
def tiny_data():
    task = D.procedural_task("blocks", 5)
    rng = np.random.default_rng(0)
    data = D.stack_examples([D.make_example(task, DCFG, rng) for _ in range(2)])
    data["task"] = np.zeros(2, np.int32)
    data["task_names"] = np.array([task.scene.name])
    return data


def test_examples_are_consistent(tiny_data):
    d = tiny_data
    assert d["points"].shape == (2, 1024, 3) and d["queries"].shape == (2, 256, 3)
    assert d["nb_idx"].shape == (2, 256, 3, TINY.local_k)
    assert np.all(d["near"][:, 128:]) and not np.any(d["near"][:, :128])  # uniform half first
    assert 0.05 < d["labels"].mean() < 0.95
    # stored points are back-projected depth in the scene-box frame: valid ones lie within the box (+ margin)
    pts = d["points"][d["valid"]]
    assert len(pts) > 0 and np.abs(pts).max() < 3.0


def test_walk_views_are_single_legal_moves_of_the_agents_pose_grid():
    """"walk" examples: every view is a pose of the scene's drone grid (the JAX action space's own c2w), each
    next pose is one of the ten moves from the last (or the same pose: no legal move), every visited cell
    centre is clear of geometry, and the carving tolerance is explore's rule (2 median proxy radii)."""
    from magijax.actions import DronePose, scene_action_space
    from magijax.gaussians import radii_from_knn, sample_proxies

    task = D.procedural_task("towers", 3)
    space = scene_action_space(task.scene)
    rng = np.random.default_rng(1)
    c2w = D.walk_views(task, 40, rng)
    lim = np.asarray(space.limits)
    grid = np.stack(np.meshgrid(*[np.arange(k) for k in lim], indexing="ij"), -1).reshape(-1, 5)
    table = np.asarray(space.c2w(DronePose(index=jnp.asarray(grid, jnp.int32))))
    # each view is exactly one pose of the grid
    match = [np.flatnonzero(np.all(np.abs(table - m).reshape(len(grid), -1) <= 1e-5, axis=1)) for m in c2w]
    assert all(len(m) == 1 for m in match)
    idx = grid[[m[0] for m in match]]
    d = np.abs(np.diff(idx, axis=0))
    d[:, 4] = np.minimum(d[:, 4], lim[4] - d[:, 4])  # azimuth wraps
    assert np.all(d.sum(1) <= 1)
    assert np.sum(d.sum(1) == 1) >= 30  # it walks
    assert np.all(task.clear(c2w[:, :3, 3].astype(np.float64)))
    dcfg = D.DataConfig(**D.WALK_DATA)
    lo, hi = task.scene.scene_box
    unit = np.median(radii_from_knn(sample_proxies(lo, hi, 20000, seed=0)))
    assert task.tolerance(dcfg) == pytest.approx(2.0 * unit, rel=1e-6)
    assert task.tolerance(D.DataConfig()) == task.shell
    with pytest.raises(ValueError, match="views"):
        D.DataConfig(views="orbit")
    with pytest.raises(ValueError, match="history"):
        D.DataConfig(max_views=100, history=32)


# one offline training configuration for the tests below: one jitted training step (`train._train_step`,
# which `train` itself calls); augmentation off, its transform is tested on its own
TCFG = T.TrainConfig(steps=20, batch_examples=2, queries_per_example=256, lr=1e-2, warmup=1, augment=False,
                     checkpoint_every_s=0.0)


def test_augmentation_is_a_yaw_rotation_a_mirror_and_a_horizontal_shift():
    """`train._augment` against analytic geometry: ``mat`` keeps the Z axis and lengths (a rotation about Z,
    mirrored in X half of the time: det -1), the shift is horizontal and within ``translate``."""
    mats, shifts = jax.jit(jax.vmap(lambda k: T._augment(k, 0.3)))(jax.random.split(jax.random.PRNGKey(0), 400))
    mats, shifts = np.asarray(mats, np.float64), np.asarray(shifts, np.float64)
    np.testing.assert_allclose(np.einsum("nij,nkj->nik", mats, mats), np.broadcast_to(np.eye(3), mats.shape),
                               atol=1e-6)
    np.testing.assert_allclose(mats[:, 2], np.broadcast_to([0.0, 0.0, 1.0], (400, 3)), atol=1e-7)
    np.testing.assert_allclose(mats[:, :, 2], np.broadcast_to([0.0, 0.0, 1.0], (400, 3)), atol=1e-7)
    det = np.linalg.det(mats)
    np.testing.assert_allclose(np.abs(det), 1.0, atol=1e-6)
    assert 150 < np.sum(det < 0) < 250  # mirrored about half of the time
    yaw = np.arctan2(mats[:, 1, 0] * np.sign(det), mats[:, 1, 1])  # the rotation angle, mirror undone
    assert np.histogram(yaw, bins=4, range=(-np.pi, np.pi))[0].min() > 60  # all headings
    assert np.all(shifts[:, 2] == 0) and np.all(np.abs(shifts[:, :2]) <= 0.3)


def test_a_few_train_steps_reduce_the_loss_on_a_tiny_fixed_batch(tiny_data):
    graphdef, params = init_model(TINY, seed=0)
    tcfg = TCFG
    opt, step = T._train_step(graphdef, TINY, tcfg)
    data = {k: jnp.asarray(tiny_data[k]) for k in T._MODEL_KEYS}

    def full_loss(p):
        prob = T.predict_examples(graphdef, p, TINY, tiny_data, batch=2)
        return T.occupancy_metrics(prob, tiny_data["labels"], tiny_data["near"], eps=1e-7)["bce"]

    before = full_loss(params)
    opt_state = opt.init(params)
    for i in range(tcfg.steps):
        params, opt_state, loss = step(params, opt_state, data, jax.random.PRNGKey(i))
    assert np.isfinite(float(loss))
    after = full_loss(params)
    assert after < 0.8 * before, (before, after)


def test_query_loss_weights_the_occupied_queries_no_ray_has_evidence_for():
    """The offline loss against float64: smoothed targets, weight ``occupied_weight`` on occupied queries with
    no carving count (free and surface counts both 0), 1 elsewhere, a weighted mean; 1 = the plain mean."""
    rng = np.random.default_rng(3)
    logits = rng.normal(0, 2, 200).astype(np.float32)
    labels = rng.integers(0, 2, 200)
    n_free, n_surface = rng.integers(0, 2, 200) * rng.integers(0, 3, 200), rng.integers(0, 2, 200)
    p = 1.0 / (1.0 + np.exp(-logits.astype(np.float64)))
    for w in (1.0, 1.5):
        tcfg = T.TrainConfig(occupied_weight=w)
        t = labels * (1 - tcfg.label_smoothing) + 0.5 * tcfg.label_smoothing
        bce = -(t * np.log(p) + (1 - t) * np.log1p(-p))
        weight = np.where((labels == 1) & (n_free == 0) & (n_surface == 0), w, 1.0)
        got = float(T.query_loss(tcfg, jnp.asarray(logits), labels, n_free, n_surface))
        assert got == pytest.approx(np.sum(weight * bce) / np.sum(weight), rel=1e-5)
    assert np.sum((labels == 1) & (n_free == 0) & (n_surface == 0)) > 20  # the weight did apply
    with pytest.raises(ValueError, match="occupied_weight"):
        T.TrainConfig(occupied_weight=0.0)


def test_metrics_on_a_hand_checked_case():
    prob = np.array([0.9, 0.2, 0.6, 0.5, 0.1])
    labels = np.array([1, 1, 0, 1, 0])
    near = np.array([True, True, True, False, False])
    m = T.occupancy_metrics(prob, labels, near)
    # predicted occupied (p > 0.5): {0, 2}; true: {0, 1, 3}: IoU = 1 / 4
    assert m["iou"] == pytest.approx(0.25)
    assert m["near_precision"] == pytest.approx(0.5) and m["near_recall"] == pytest.approx(0.5)
    expect = -np.mean(np.log([0.9, 0.2, 0.4, 0.5, 0.9]))
    assert m["bce"] == pytest.approx(expect)
    # carving's hard 0 on an occupied query costs -log(eps)
    assert T.occupancy_metrics(np.array([0.0]), np.array([1]), np.array([True]))["bce"] == pytest.approx(-np.log(T.BCE_EPS))


def plane_map(n_proxies=64):
    """A map of a z = 0 plane seen from above, proxies above (free) and on (surface) the plane."""
    rng = np.random.default_rng(4)
    state = init_map(256, 4, n_proxies, np.array([[-5.0, -5.0, -1.0], [5.0, 5.0, 4.0]]), points_per_view=128)
    pts = np.concatenate([rng.uniform(-5, 5, (200, 2)), np.zeros((200, 1))], 1).astype(np.float32)
    state = state.replace(points=state.points.at[:200].set(pts), point_count=jnp.int32(200),
                          cameras=state.cameras.at[0].set(jnp.array([0.0, 0.0, 3.0])), camera_count=jnp.int32(1))
    proxies = np.concatenate([rng.uniform(-4, 4, (n_proxies, 2)), np.zeros((n_proxies, 1))], 1).astype(np.float32)
    proxies[: n_proxies // 2, 2] = rng.uniform(1.0, 3.0, n_proxies // 2)  # above: free
    n_free = np.zeros(n_proxies, np.int32)
    n_free[: n_proxies // 2] = 1
    n_surface = 1 - n_free
    return state.replace(n_free=jnp.asarray(n_free), n_surface=jnp.asarray(n_surface)), proxies


def test_online_step_learns_carving_labels_inside_jit():
    graphdef, params = init_model(TINY, seed=1)
    opt = optax.adam(1e-2)
    step = jax.jit(T.make_online_train_step(graphdef, TINY, opt, n_samples=32))
    state, proxies = plane_map()
    opt_state = opt.init(params)
    losses = []
    for i in range(15):
        params, opt_state, loss = step(params, opt_state, state, proxies, jax.random.PRNGKey(i))
        losses.append(float(loss))
    assert np.all(np.isfinite(losses))
    assert np.mean(losses[-3:]) < 0.7 * np.mean(losses[:3])
    # no label yet: loss 0, parameters and optimizer state unchanged
    blank = state.replace(n_free=jnp.zeros_like(state.n_free), n_surface=jnp.zeros_like(state.n_surface))
    p2, o2, loss = step(params, opt_state, blank, proxies, jax.random.PRNGKey(99))
    assert float(loss) == 0.0
    for a, b in zip(jax.tree_util.tree_leaves((params, opt_state)), jax.tree_util.tree_leaves((p2, o2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))


def test_online_step_in_parts_adds_up_to_the_whole_batch():
    """The samples in 2 or 3 parts (the last padded with weight-0 samples): the same loss and gradient as
    one part, up to float32 rounding (plain SGD at rate 1, so the parameter change is the gradient)."""
    graphdef, params = init_model(TINY, seed=3)
    opt = optax.sgd(1.0)
    state, proxies = plane_map()
    key = jax.random.PRNGKey(5)
    runs = {k: jax.jit(T.make_online_train_step(graphdef, TINY, opt, n_samples=40, parts=k))(
        params, opt.init(params), state, proxies, key) for k in (1, 2, 3)}
    whole = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: a - b, runs[1][0], params))
    assert float(runs[1][2]) > 0.1
    for k in (2, 3):
        np.testing.assert_allclose(float(runs[k][2]), float(runs[1][2]), rtol=1e-6)
        got = jax.tree_util.tree_leaves(jax.tree_util.tree_map(lambda a, b: a - b, runs[k][0], params))
        for a, b, p in zip(got, whole, jax.tree_util.tree_leaves(params)):
            # the change is read off float32 parameters: a few ulps of the parameters' size, besides rounding
            ulp = 4 * np.finfo(np.float32).eps * float(np.max(np.abs(np.asarray(p))))
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-4,
                                       atol=ulp + 1e-6 * float(np.max(np.abs(np.asarray(b)))))
    with pytest.raises(ValueError, match="parts"):
        T.make_online_train_step(graphdef, TINY, opt, parts=0)


def test_run_state_round_trip_and_mismatch(tmp_path):
    graphdef, params = init_model(TINY, seed=2)
    opt = optax.adamw(1e-3)
    opt_state = opt.init(params)
    key = jax.random.PRNGKey(7)
    path = tmp_path / "run_state.npz"
    T.save_run_state(path, params, opt_state, 12, key, {"loss": [0.5]}, {"a": 1})
    p2, o2, k2, step, hist = T.load_run_state(path, params, opt_state, jax.random.PRNGKey(0), {"a": 1})
    assert step == 12 and hist == {"loss": [0.5]}
    for a, b in zip(jax.tree_util.tree_leaves((params, opt_state, key)), jax.tree_util.tree_leaves((p2, o2, k2))):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    with pytest.raises(ValueError, match="another configuration"):
        T.load_run_state(path, params, opt_state, key, {"a": 2})


class _Killed(BaseException):
    """What a SIGKILL right after a checkpoint leaves: the files on disk, nothing else."""


def test_killed_training_resumes_to_the_same_weights_and_a_stale_state_starts_over(tiny_data, tmp_path,
                                                                                   monkeypatch, capsys):
    graphdef, params = init_model(TINY, seed=3)
    tcfg = TCFG
    ref, ref_hist = T.train(graphdef, params, TINY, tcfg, tiny_data, run_dir=tmp_path / "a", progress=False)
    save = T.save_run_state

    def save_then_die(path, p, o, step, *args):
        save(path, p, o, step, *args)
        if step == 2:
            raise _Killed

    monkeypatch.setattr(T, "save_run_state", save_then_die)
    with pytest.raises(_Killed):
        T.train(graphdef, params, TINY, tcfg, tiny_data, run_dir=tmp_path / "b", progress=False)
    monkeypatch.setattr(T, "save_run_state", save)
    got, hist = T.train(graphdef, params, TINY, tcfg, tiny_data, run_dir=tmp_path / "b", progress=False)
    assert "resuming" in capsys.readouterr().out
    for a, b in zip(jax.tree_util.tree_leaves(ref), jax.tree_util.tree_leaves(got)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert hist["loss"] == ref_hist["loss"] and hist["last_step"] == tcfg.steps
    # other data (or other training settings, code): the old state is set aside, training starts over and
    # says why (the same configuration: its compiled step is reused)
    flipped = dict(tiny_data, labels=1 - tiny_data["labels"])
    assert T.data_digest(flipped) != T.data_digest(tiny_data) == T.data_digest(dict(tiny_data))
    T.train(graphdef, params, TINY, tcfg, flipped, run_dir=tmp_path / "b", progress=False)
    assert "was written with another data: training starts over" in capsys.readouterr().out
    assert (tmp_path / "b" / "run_state.stale.npz").is_file()
    other = T.TrainConfig(**{**tcfg.to_dict(), "lr": 5e-3})
    meta = {"model": TINY.to_dict(), "train": other.to_dict(), "code": "another", "data": T.data_digest(flipped)}
    with pytest.raises(T.StaleRunState) as e:
        T.load_run_state(tmp_path / "b" / "run_state.npz", params, T.make_optimizer(other).init(params),
                         jax.random.PRNGKey(0), meta)
    assert e.value.differs == ["code", "train"]
