"""Batched episodes (`explore_batch`), sharding over devices, and grids (`magijax.grid`, locally and on Ray)."""

import json
import os
import signal
import subprocess
import sys
import textwrap
import time

import numpy as np
import pytest

from conftest import experiment_script
from magijax.explore import batch_rows, compiled_programs, explore_batch, padded_size
from magijax.grid import load_records, resolve_jobs, run_grid

TIMING = ("wall_s", "compile_s", "plan_s", "step_s", "batch")


def same_episode(a: dict, b: dict) -> None:
    """Two metrics.json contents equal bit for bit, wall times and batch size aside."""
    assert set(a) == set(b)
    for k in a:
        if k not in TIMING:
            assert a[k] == b[k], k


# two scenes (an outdoor and an indoor one, other grid shapes), three (N_b, N_d) settings, N_f = 2, greedy
MIXED = [dict(scene="castle_60m", policy="magician", seed=0, n_beams=3, horizon=3),
         dict(scene="vizdoom_my_way_home", policy="magician", seed=1, n_beams=2, horizon=2, replan_every=2),
         dict(scene="castle_60m", policy="greedy", seed=2),
         dict(scene="vizdoom_my_way_home", policy="magician", seed=3, n_beams=3, horizon=3)]


def test_batch_equals_each_episode_alone_and_compiles_once():
    """Each episode of a batch that mixes scenes, policies and (N_b, N_d, N_f) is the episode alone. The four
    run as two batches of two (each pair mixes scenes; one mixes policies); alone here means in a batch of its
    own compiled for the batch's static sizes (3, 3), which pads to the same two rows: one compiled program
    (the learned backend) for the pairs and the four alone. That an episode compiled for its own cell equals it
    masked in a larger one is test_ablate's batched ablation (every cell, greedy included, alone against
    batches of two)."""
    step = compiled_programs()["step"]
    eps = explore_batch(MIXED[:2], steps=3, preset="tiny") + explore_batch(MIXED[2:], steps=3, preset="tiny")
    assert [e.batch for e in eps] == [2] * 4
    n = step._cache_size()
    for spec, ep in zip(MIXED, eps):
        alone = explore_batch([spec], steps=3, preset="tiny", max_sizes=(3, 3))[0]
        assert alone.batch == 1
        same_episode(ep.metrics(), alone.metrics())
    assert eps[0].config["n_beams"] == 3 and eps[1].config["replan_every"] == 2
    assert len(set(map(tuple, (e.actions for e in eps)))) > 1  # the episodes did differ
    assert step._cache_size() == n  # the four alone ran the pairs' program
    # other scenes, seeds, starts and settings at the same static sizes reuse the compiled step
    other = [dict(MIXED[i], seed=10 + i, start=i, scene=("bullring_arena", "openarena_oa_dm4")[i % 2])
             for i in range(4)]
    other[0]["horizon"], other[2]["policy"] = 1, "magician"
    explore_batch(other[:2], steps=1, preset="tiny", max_sizes=(3, 3))
    explore_batch(other[2:], steps=1, preset="tiny", max_sizes=(3, 3))
    assert step._cache_size() == n


def test_imagination_probe_reads_episodes_without_changing_them():
    """`explore_batch`'s probe, `experiments/imagination.py`'s, on a tiny episode (the learned backend at
    (N_b, N_d) = (3, 3), the alone program of the test above): the episode is the one `explore` gives without
    a probe (coverage, actions, gains); the imagined gain the probe renders for the executed move is the gain
    the search planned for it; a candidate's added coverage is a share in [0, 1]; the novelty taken while
    hidden or outside the view is part of all the novelty taken; the uncovered samples' states add up to 1."""
    probe_mod = experiment_script("imagination")
    spec = dict(scene="castle_60m", policy="magician", seed=0, start=0)
    plain = explore_batch([spec], 4, "tiny")[0]
    probe = probe_mod.Probe(1, diagnose_every=2)
    seen = explore_batch([spec], 4, "tiny", probe=probe)[0]
    np.testing.assert_array_equal(seen.coverage, plain.coverage)
    np.testing.assert_array_equal(seen.actions, plain.actions)
    np.testing.assert_array_equal(seen.gains, plain.gains)
    rows = probe.rows[0]
    assert [r["t"] for r in rows] == list(range(5))
    for t, r in enumerate(rows[:-1]):
        a = int(seen.actions[t])
        np.testing.assert_allclose(r["imag_gain"][a], seen.gains[t], rtol=1e-5, atol=1e-3)
        added = np.array(r["real_added"])
        assert np.all((added >= 0) & (added <= 1))
        assert np.isclose(r["coverage"], seen.coverage[t])
        assert r["lost_hidden"] + r["lost_outside"] <= r["lost"] + 1e-3
    assert [d["t"] for d in probe.diagnoses[0]] == [0, 2, 4]
    d = probe.diagnoses[0][-1]
    assert np.isclose(sum(d[k] for k in probe_mod.STATES), 1.0)
    # the occupancy accuracy: every proxy in exactly one class; per answer source, the confusion counts add up
    # to the truly occupied ones of the class; pooled BCE is the mean of the per-proxy losses
    acc = d["accuracy"]
    total = sum(acc[c]["n"] for c in probe_mod.STATES)
    assert total == seen.config["n_proxies"]
    for c in probe_mod.STATES:
        for src in ("learned", "carving"):
            r = acc[c][src]
            assert r["tp"] + r["fn"] == acc[c]["occupied"] and r["tp"] + r["fp"] <= acc[c]["n"]
            assert r["bce_sum"] >= 0
    pooled = probe_mod.pooled_accuracy([dict(diagnoses=probe.diagnoses[0])])
    for c in probe_mod.STATES:
        nn = sum(x["accuracy"][c]["n"] for x in probe.diagnoses[0])
        want = sum(x["accuracy"][c]["learned"]["bce_sum"] for x in probe.diagnoses[0]) / max(nn, 1)
        assert np.isclose(pooled[c]["learned"]["bce"], want) and np.isclose(pooled[c]["share"] * 3 * total, nn)
    # carving answers 0.5 where it has no evidence: its BCE there is exactly log 2
    for c in ("never_seen", "no_evidence"):
        if acc[c]["n"]:
            assert np.isclose(acc[c]["carving"]["bce_sum"] / acc[c]["n"], np.log(2), rtol=1e-6)


def test_padding_keeps_two_episodes_per_device():
    assert [padded_size(b, 1) for b in (1, 2, 3)] == [2, 2, 3]
    assert [padded_size(b, 2) for b in (1, 3, 4, 5)] == [4, 4, 4, 6]
    # every shard gets a real episode before any gets a second one; the padding ends each shard
    assert batch_rows(2, 4, 2) == [0, 2] and batch_rows(3, 4, 2) == [0, 2, 1]
    assert batch_rows(5, 6, 2) == [0, 3, 1, 4, 2] and batch_rows(3, 3, 1) == [0, 1, 2]


# one setting, so that every batching of the grid below (batches of two, of one) runs one compiled program,
# which the grid workers and the CLI load from the compilation cache (masking is tested elsewhere)
GRID = [dict(scene=s, policy="magician", seed=k, n_beams=2, horizon=2, occupancy="carving")
        for s, k in (("castle_60m", 0), ("castle_60m", 1), ("vizdoom_my_way_home", 0))]


def without_load(rec: dict) -> dict:
    return {k: v for k, v in rec.items() if k != "load_avg"}


@pytest.fixture(scope="module")
def local_grid(tmp_path_factory):
    """GRID run locally in batches of two (a pair and one alone), and its output folder."""
    out = tmp_path_factory.mktemp("grid") / "local"
    return run_grid(GRID, out, steps=3, preset="tiny", batch_size=2, progress=False), out


def test_grid_on_ray_equals_local_and_resumes(local_grid, tmp_path):
    ray = pytest.importorskip("ray", reason="the [cluster] extra (Ray) is part of the test extras")
    local, out = local_grid
    files = sorted((out / "episodes").rglob("*.json"))
    assert len(files) == 3 and not list(out.rglob("*.tmp"))
    for rec, spec in zip(local, GRID):
        assert rec["config"]["n_beams"] == spec["n_beams"] and rec["spec"]["scene"] == spec["scene"]
    ray.init(num_cpus=2, include_dashboard=False, log_to_driver=False)
    try:
        on_ray = run_grid(GRID, tmp_path / "ray", steps=3, preset="tiny", batch_size=2, ray="auto", progress=False)
    finally:
        ray.shutdown()
    for a, b in zip(local, on_ray):
        same_episode(without_load(a), without_load(b))
    # a rerun runs nothing; other settings are other episodes, never the old results
    stamp = [f.stat().st_mtime_ns for f in files]
    again = run_grid(GRID, out, steps=3, preset="tiny", batch_size=2, progress=False)
    assert again == local and [f.stat().st_mtime_ns for f in files] == stamp
    assert load_records(out, resolve_jobs(GRID, 4, "tiny")) == [None] * 3


KILLED = textwrap.dedent("""
    import sys
    from magijax.grid import run_grid
    sys.path.insert(0, sys.argv[2])
    from test_batch import GRID
    run_grid(GRID, sys.argv[1], steps=3, preset="tiny", batch_size=1, progress=False)
""")


def test_killed_grid_resumes_to_the_same_results(local_grid, tmp_path):
    reference = local_grid[0]  # batches of two there, of one here: the same episodes
    out = tmp_path / "killed"
    proc = subprocess.Popen([sys.executable, "-c", KILLED, str(out), os.path.dirname(__file__)],
                            start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "episodes").rglob("*.json")) and proc.poll() is None:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)  # the grid and its workers, mid-grid
    proc.wait()
    n_done = len(list((out / "episodes").rglob("*.json")))
    assert 1 <= n_done, proc.stderr.read().decode()[-2000:]
    resumed = run_grid(GRID, out, steps=3, preset="tiny", batch_size=1, progress=False)
    for a, b in zip(reference, resumed):
        same_episode(without_load(a), without_load(b))
    # a damaged result file (a crash of the file system, not of the grid) is run again, not fatal
    files = sorted((out / "episodes").rglob("*.json"))
    files[0].write_text('{"auc": 0.')
    again = run_grid(GRID, out, steps=3, preset="tiny", batch_size=1, progress=False)
    assert [r["coverage"] for r in again] == [r["coverage"] for r in reference]


def test_ctrl_c_stops_a_grid_with_one_line_and_it_resumes(tmp_path):
    grid = GRID + [dict(GRID[0], seed=s) for s in range(2, 8)]  # long enough to be interrupted
    specs = tmp_path / "grid.json"
    specs.write_text(json.dumps(grid))
    out = tmp_path / "grid"
    # `magijax grid`, with Python's Ctrl-C handler put back first: a shell's background job (CI) starts with
    # SIGINT ignored, which the child inherits (done in the child's Python, not in a preexec_fn, which would run
    # Python between fork and exec in a process with JAX's threads)
    launch = ("import signal, sys; signal.signal(signal.SIGINT, signal.default_int_handler); "
              "from magijax.cli import main; sys.exit(main())")
    cmd = [sys.executable, "-c", launch, "grid", "--specs", str(specs), "--out", str(out), "--steps", "3",
           "--preset", "tiny", "--batch-size", "1"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.time() + 300
    while time.time() < deadline and not list((out / "episodes").rglob("*.json")) and proc.poll() is None:
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGINT)  # what Ctrl-C sends to the terminal's process group
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 130 and "Traceback" not in err, err[-2000:]
    assert "interrupted:" in err and "rerun the same command to resume" in err
    assert 1 <= len(list((out / "episodes").rglob("*.json"))) < len(grid)
    done = run_grid(grid, out, steps=3, preset="tiny", batch_size=2, progress=False)  # other batches
    assert [r["spec"]["seed"] for r in done] == [0, 1, 0, 2, 3, 4, 5, 6, 7]
