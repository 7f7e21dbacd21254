"""The occupancy network: shapes, range, permutation invariance, presets, checkpoints."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from magijax.occupancy import model as M

TINY = M.OccupancyConfig(name="tiny", global_points=16, global_dim=16, global_blocks=1, global_heads=2, global_qk=4,
                         global_ffn=16, global_out=16, local_k=4, local_scales=3, downsample=2, local_dim=12,
                         local_blocks=1, local_heads=2, local_qk=4, local_ffn=16, local_out=8, query_hidden=(8, 8),
                         head_hidden=(16,), chunk=64)


def random_map(rng, c=96, n_valid=70, k=6, n_cams=4):
    points = rng.uniform(-1, 1, (c, 3)).astype(np.float32)
    valid = np.zeros(c, bool)
    valid[rng.choice(c, n_valid, replace=False)] = True
    cams = rng.uniform(-2, 2, (k, 3)).astype(np.float32)
    cam_valid = np.arange(k) < n_cams
    return points, valid, cams, cam_valid


@pytest.fixture(scope="module")
def tiny():
    return M.init_model(TINY, seed=0)


@pytest.fixture(scope="module")
def predict(tiny):
    """jitted ``predict(params, points, valid, cams, cam_valid, queries, chunk=None, evidence=None)``."""
    graphdef, _ = tiny
    return jax.jit(lambda p, pts, v, c, cv, q, chunk=None, evidence=None: M.predict_logits(
        graphdef, p, TINY, pts, v, c, cv, q, chunk=chunk, evidence=evidence), static_argnames="chunk")


def test_shapes_and_probability_range(tiny, predict):
    _, params = tiny
    rng = np.random.default_rng(0)
    points, valid, cams, cam_valid = random_map(rng)
    queries = rng.uniform(-1.5, 1.5, (150, 3)).astype(np.float32)  # 3 chunks, the last one padded
    logits = predict(params, points, valid, cams, cam_valid, queries)
    assert logits.shape == (150,) and logits.dtype == jnp.float32
    prob = np.asarray(jax.nn.sigmoid(logits))
    assert np.all(np.isfinite(prob)) and np.all((prob >= 0) & (prob <= 1))
    assert prob.std() > 0  # depends on the query
    # chunking does not change the answer
    one = predict(params, points, valid, cams, cam_valid, queries, chunk=150)
    np.testing.assert_allclose(np.asarray(one), np.asarray(logits), atol=1e-5)
    # carving evidence enters the prediction; None means zero counts (never observed)
    ev = np.stack([rng.integers(0, 3, 150), rng.integers(0, 2, 150)], -1).astype(np.float32)
    with_ev = np.asarray(predict(params, points, valid, cams, cam_valid, queries, evidence=ev))
    assert np.abs(with_ev - np.asarray(logits)).max() > 1e-4
    zeros = predict(params, points, valid, cams, cam_valid, queries, evidence=np.zeros_like(ev))
    np.testing.assert_allclose(np.asarray(zeros), np.asarray(logits), atol=1e-5)
    # an empty map still gives finite probabilities
    empty = predict(params, points, np.zeros_like(valid), cams, np.zeros_like(cam_valid), queries)
    assert np.all(np.isfinite(np.asarray(empty)))


def test_invariant_to_permutations_of_the_surface_buffer_and_camera_history(tiny, predict):
    _, params = tiny
    rng = np.random.default_rng(1)
    points, valid, cams, cam_valid = random_map(rng)
    queries = rng.uniform(-1, 1, (40, 3)).astype(np.float32)
    base = np.asarray(predict(params, points, valid, cams, cam_valid, queries))
    perm, cperm = rng.permutation(len(points)), rng.permutation(len(cams))
    moved = np.asarray(predict(params, points[perm], valid[perm], cams[cperm], cam_valid[cperm], queries))
    np.testing.assert_allclose(moved, base, atol=1e-5)
    # and the output does depend on the cloud
    points2 = points.copy()
    points2[valid] += 0.3
    assert np.abs(np.asarray(predict(params, points2, valid, cams, cam_valid, queries)) - base).max() > 1e-3


def test_network_is_a_set_function_of_neighbours_and_global_points(tiny):
    graphdef, params = tiny
    from flax import nnx

    model = jax.jit(lambda *a: nnx.merge(graphdef, params)(*a))
    rng = np.random.default_rng(2)
    q, s, k = 5, TINY.local_scales, TINY.local_k
    gp = rng.normal(size=(TINY.global_points, 3)).astype(np.float32)
    gm = np.arange(TINY.global_points) < 12
    off = rng.normal(size=(q, s, k, 3)).astype(np.float32) * 0.1
    mask = rng.random((q, s, k)) < 0.8
    queries = rng.normal(size=(q, 3)).astype(np.float32)
    harm = rng.normal(size=(q, 64)).astype(np.float32) * 0.05
    base = np.asarray(model(gp, gm, off, mask, queries, harm))
    pg, pk = rng.permutation(TINY.global_points), rng.permutation(k)
    moved = np.asarray(model(gp[pg], gm[pg], off[:, :, pk], mask[:, :, pk], queries, harm))
    np.testing.assert_allclose(moved, base, atol=1e-5)
    # masked neighbours are ignored whatever their coordinates
    off2 = np.where(mask[..., None], off, 123.0).astype(np.float32)
    np.testing.assert_allclose(np.asarray(model(gp, gm, off2, mask, queries, harm)), base, atol=1e-5)


def test_presets_parameter_counts():
    small = M.count_params(M.abstract_model(M.SMALL)[1])
    paper = M.count_params(M.abstract_model(M.PAPER)[1])
    assert 100_000 < small < 500_000
    assert 2.1e6 < paper < 2.5e6  # the paper: about 2.26 M
    assert M.PAPER.head_in == 1856 + 3 + 4  # the paper's 1856, 3 valid-neighbour shares, 4 evidence features
    assert M.preset("small") is M.SMALL
    with pytest.raises(ValueError, match="unknown occupancy preset"):
        M.preset("huge")


def test_checkpoint_round_trip_is_bit_exact(tmp_path, tiny, predict):
    graphdef, params = tiny
    M.save_checkpoint(tmp_path / "occ", TINY, params, meta={"note": "test"})
    cfg, graphdef2, params2, info = M.load_checkpoint(tmp_path / "occ.msgpack", expect=TINY)
    assert cfg == TINY and info["meta"] == {"note": "test"} and info["n_params"] == M.count_params(params)
    a, b = jax.tree_util.tree_leaves(params), jax.tree_util.tree_leaves(params2)
    assert len(a) == len(b)
    for x, y in zip(a, b):
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))
    rng = np.random.default_rng(3)
    points, valid, cams, cam_valid = random_map(rng)
    q = rng.uniform(-1, 1, (10, 3)).astype(np.float32)
    assert graphdef2 == graphdef
    np.testing.assert_array_equal(np.asarray(predict(params, points, valid, cams, cam_valid, q)),
                                  np.asarray(predict(params2, points, valid, cams, cam_valid, q)))


def test_corrupt_or_mismatched_checkpoints_raise_clear_errors(tmp_path, tiny):
    _, params = tiny
    wpath, cpath = M.save_checkpoint(tmp_path / "occ", TINY, params)
    data = bytearray(wpath.read_bytes())
    data[len(data) // 2] ^= 0xFF
    wpath.write_bytes(bytes(data))
    with pytest.raises(ValueError, match=r"occ\.msgpack are corrupt"):
        M.load_checkpoint(tmp_path / "occ")
    wpath.write_bytes(b"not msgpack at all")  # consistent checksum, garbage content
    info = json.loads(cpath.read_text())
    import hashlib

    info["weights_sha256"] = hashlib.sha256(b"not msgpack at all").hexdigest()
    cpath.write_text(json.dumps(info))
    with pytest.raises(ValueError, match=r"occ\.msgpack"):
        M.load_checkpoint(tmp_path / "occ")
    M.save_checkpoint(tmp_path / "occ", TINY, params)
    with pytest.raises(ValueError, match="another config"):
        M.load_checkpoint(tmp_path / "occ", expect=M.SMALL)
    info = json.loads(cpath.read_text())
    info["config"]["local_dim"] = 24  # edited config: the hash no longer matches
    cpath.write_text(json.dumps(info))
    with pytest.raises(ValueError, match="config hash"):
        M.load_checkpoint(tmp_path / "occ")
    cpath.write_text("{ truncated")
    with pytest.raises(ValueError, match=r"occ\.json is corrupt"):
        M.load_checkpoint(tmp_path / "occ")
    with pytest.raises(FileNotFoundError, match="nothing"):
        M.load_checkpoint(tmp_path / "nothing")
