"""Planning-step latency: the compiled beam search against the same search as Python loops.

    python experiments/speed_planner.py [--scene castle_60m] [--n-gaussians 20000] [--height 64]
        [--width 112] [--beams 10] [--horizon 10] [--repeats 5] [--loop-repeats 2] [--mode fast]

Setting (the `cpu` preset): drone space over the scene's pose grid, N_b = N_d = 10, one
planning image of 64 x 112 (60 deg vertical FoV), 20k Imagined Gaussians. No occupancy model is involved:
half the Gaussians are true-surface samples (jittered by 0.5% of S) with occupancy 0.8, half are uniform
free-space proxies in the scene box at occupancy 0.5 (transparent, as never-seen proxies are), so the
renderer sees a realistic mix. d_th = S / 2, tolerance = 0.01 S, safety radius = 0.02 S.

Rows, all measured in this one run on the same machine:
- compiled: `jax.jit(make_plan_step(config))`: compile time (trace + lower + XLA compile) and latency
  (best and median of `--repeats` calls after a warm-up);
- compiled, view cache reused: the same plan step called as a loop calls it, with the `ViewCache` of each
  call passed to the next and donated (``jax.jit(plan_step, donate_argnums=1)``), so a search neither
  allocates nor zeroes its cache; its plan, made in the cache a search from the next start pose left, is
  checked to be the first row's bit for bit;
- compiled, views shared out: the same plan step with ``view_axis`` inside `jax.shard_map` over every host
  device (the CPU split one device per core, `config.use_host_devices`, as the CLI and an episode alone
  run it: each search step's views are rendered by the devices in turn and gathered); its beams are checked
  against the one-device plan's. Only with more than one host device;
- python loops: the authors' structure, one Python loop over steps, beams and actions, one call of the
  jitted renderer + gain per valid candidate, a host-side sort, one jitted `mark_observed` per kept beam
  (all its small jitted pieces compiled before timing). Its plan is checked against the compiled one.
The searches are timed in interleaved rounds, one call of each per round (``--repeats`` rounds; the loops
take part in the first ``--loop-repeats``), so that the machine's drifts in speed fall on every row alike.
The ratio is python-loop latency / compiled latency. The 1-minute load average before and after the timing
is printed with each row, because the machine is shared, and so is this process's CPU time. For each
compiled row the temporary memory of its program (XLA's memory analysis) and the minor page faults of one
more call (the fresh memory it touches) are printed.

`bench_planner(args)` is the section function for experiments/speed.py's ``SECTIONS`` hook.
"""

from __future__ import annotations

import argparse
import functools
import os
import platform
import resource
import time

import jax
import numpy as np
import trimesh

from magijax import Camera, load_scene
from magijax.actions import legal_moves, scene_action_space
from magijax.explore import VIEW_AXIS
from magijax.gain import coverage_gain, mark_observed
from magijax.gaussians import Gaussians, sample_proxies
from magijax.planner import PlannerConfig, PlanState, ViewCache, make_plan_step
from magijax.share import replicated
from magijax.splat import render


def load() -> str:
    return "%.2f" % os.getloadavg()[0]


def benchmark_gaussians(scene, n: int, seed: int = 0) -> Gaussians:
    """``n`` Gaussians: half jittered true-surface samples (occupancy 0.8), half free proxies (0.5)."""
    rng = np.random.default_rng(seed)
    surf, _ = trimesh.sample.sample_surface(scene.mesh, n // 2, seed=seed)
    surf = surf + rng.normal(0.0, 0.005 * scene.scale, surf.shape)
    free = sample_proxies(scene.scene_box[0], scene.scene_box[1], n - n // 2, seed=seed)
    occ = np.r_[np.full(n // 2, 0.8), np.full(n - n // 2, 0.5)]
    return Gaussians.from_proxies(np.concatenate([surf, free]).astype(np.float32), occ)


def python_loop_search(g, cam, start, space, n_beams, horizon, d_th, tolerance, safety_radius, mode, fns=None):
    """The same beam search with Python loops over steps, beams and actions (the authors' structure).

    Returns (actions, value, number of renders) and the jitted pieces (to reuse them warm)."""
    if fns is None:
        view = jax.jit(lambda gn, c: (lambda r: (coverage_gain(r, d_th), r.depth))(render(gn, cam, c, mode=mode)))
        mark = jax.jit(lambda gn, c, d: mark_observed(gn, cam, c, d, tolerance))
        moves = jax.jit(lambda s: legal_moves(space, s, g, safety_radius))
        pose = jax.jit(space.c2w)
        fns = (view, mark, moves, pose)
    view, mark, moves, pose = fns
    A = space.n_actions
    beams = [(start, g.novelty, np.float32(0.0), [])]  # (pose state, novelty [N], value, actions)
    renders = 0
    for _ in range(horizon):
        cands = []
        for b, (state, nov, value, path) in enumerate(beams):
            nxt, valid = moves(state)
            valid = np.asarray(valid)
            gn = g.replace(novelty=nov)
            for a in range(A):
                if not valid[a]:
                    continue
                s = jax.tree_util.tree_map(lambda x: x[a], nxt)
                c = pose(s)
                gain, depth = view(gn, c)
                renders += 1
                cands.append((value + np.float32(gain), b * A + a, s, c, depth))
        if not cands:
            break
        cands.sort(key=lambda x: (-x[0], x[1]))  # ties to the lower b * A + a, as the compiled search
        beams = [(s, mark(g.replace(novelty=beams[i // A][1]), c, d), v, beams[i // A][3] + [i % A])
                 for v, i, s, c, d in cands[:n_beams]]
    return (beams[0][3], float(beams[0][2]), renders), fns


def timed(fn, repeats):
    """(best wall s, median wall s, best CPU s of this process) over ``repeats`` calls."""
    wall, cpu = [], []
    for _ in range(repeats):
        t, c = time.perf_counter(), time.process_time()
        fn()
        wall.append(time.perf_counter() - t)
        cpu.append(time.process_time() - c)
    return min(wall), float(np.median(wall)), min(cpu)


def timed_rounds(calls) -> dict:
    """`timed` for several functions in interleaved rounds, one call of each per round, so that the machine's
    drifts in speed fall on each alike. ``calls``: ``(name, fn, repeats)``; a function takes part in the first
    ``repeats`` rounds. Returns ``{name: (best wall s, median wall s, best CPU s)}``."""
    samples = {name: [] for name, _, _ in calls}
    for r in range(max(n for _, _, n in calls)):
        for name, fn, n in calls:
            if r < n:
                samples[name].append(timed(fn, 1))
    return {name: (min(w for w, _, _ in got), float(np.median([w for w, _, _ in got])), min(c for _, _, c in got))
            for name, got in samples.items()}


PLANNER_DEFAULTS = dict(scene="castle_60m", n_gaussians=20000, height=64, width=112, beams=10, horizon=10,
                        planner_repeats=5, loop_repeats=2, mode=None, start=0)


def benchmark_setting(scene_name: str, n_gaussians: int, height: int, width: int, start: int = 0):
    """The benchmark's setting (module docstring): (scene, camera, drone space, Gaussians, start pose state,
    d_th, tolerance, safety radius)."""
    scene = load_scene(scene_name)
    cam = Camera.from_fov(height, width, 60.0)
    space = scene_action_space(scene, "drone")
    g = benchmark_gaussians(scene, n_gaussians)
    S = scene.scale
    return scene, cam, space, g, space.state(scene.start_indices[start]), S / 2, 0.01 * S, 0.02 * S


def bench_planner(args) -> list[dict]:
    """The planner section: prints the table and returns one dict per row.

    ``args`` is any namespace; missing attributes take `PLANNER_DEFAULTS` (so experiments/speed.py can
    register this as ``SECTIONS["planner"]`` with its own arguments).
    """
    a = {k: getattr(args, k, v) for k, v in PLANNER_DEFAULTS.items()}
    a["mode"] = a["mode"] if isinstance(a["mode"], str) else None
    from magijax.splat import DEFAULT_MODE

    scene, cam, space, g, start, d_th, tol, safety = benchmark_setting(a["scene"], a["n_gaussians"], a["height"],
                                                                       a["width"], a["start"])
    S = scene.scale
    mode = a["mode"] or DEFAULT_MODE
    n_beams, horizon = a["beams"], a["horizon"]

    dev = jax.devices()[0]
    print(f"planner: device {dev.platform} {dev.device_kind} | {platform.processor() or platform.machine()} | "
          f"{os.cpu_count()} cores | jax {jax.__version__}")
    print(f"setting: scene {scene.name} (S = {S:.1f} m, grid {list(space.shape)}), {g.n} Gaussians, "
          f"{cam.height} x {cam.width}, N_b = {n_beams}, N_d = {horizon}, mode {mode}, "
          f"A = {space.n_actions}, start {scene.start_indices[a['start']].tolist()}")
    rows, plans = [], {}
    variants = [("compiled plan_step, view cache (default)", True, False, False),
                ("compiled plan_step, view_cache=False", False, False, False),
                ("compiled plan_step, view cache reused between calls (donated)", True, False, True)]
    devices = jax.local_devices()
    if len(devices) > 1:
        variants.append((f"compiled plan_step, view cache, views shared over {len(devices)} host devices", True,
                         True, False))
    runs = []  # (name, call, repeats, compile s, views); timed below in interleaved rounds
    memory = []
    for name, cache, shared, reuse in variants:
        config = PlannerConfig(cam=cam, space=space, d_th=d_th, tolerance=tol, safety_radius=safety,
                               max_beams=n_beams, max_horizon=horizon, mode=mode, view_cache=cache,
                               view_axis=VIEW_AXIS if shared else None)
        state = PlanState.create(config, g, start)
        fn = make_plan_step(config)
        if shared:
            fn = replicated(fn, jax.sharding.Mesh(np.array(devices), (VIEW_AXIS,)))
        t = time.perf_counter()
        if reuse:  # the cache of each call goes into the next (ViewCache: only what a search wrote counts)
            held = {"cache": ViewCache.create(config, g, start)}
            compiled = jax.jit(fn, donate_argnums=1).lower(state, held["cache"]).compile()

            def call(c=compiled, s=state, held=held):
                plan = c(s, held["cache"])
                held["cache"] = plan.cache
                return jax.block_until_ready(plan)
        else:
            compiled = jax.jit(fn).lower(state).compile()
            call = functools.partial(lambda c, s: jax.block_until_ready(c(s)), compiled, state)
        compile_s = time.perf_counter() - t
        if reuse:  # the plan compared below is made in the cache a search from the next start pose left
            other = scene.start_indices[(a["start"] + 1) % len(scene.start_indices)]
            call(s=state.replace(pose=space.state(other)))
        plans[name] = plan = call().replace(cache=None)  # warm-up (the plans compared hold no cache)
        runs.append((name, call, a["planner_repeats"], compile_s, int(plan.n_views)))
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
        call()  # one more, untimed: the minor page faults of a call (fresh memory the call touches)
        faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - faults
        memory.append(f"memory of {name}: temporaries {compiled.memory_analysis().temp_size_in_bytes / 2**20:.1f} "
                      f"MiB, minor page faults of a call {faults}")

    (_, _, _), fns = python_loop_search(g, cam, start, space, n_beams, 1, d_th, tol, safety, mode)  # compile
    result = {}

    def loop():
        result["out"], _ = python_loop_search(g, cam, start, space, n_beams, horizon, d_th, tol, safety, mode, fns)

    loop()  # a warm-up, as each compiled search gets
    loop_actions, loop_value, renders = result["out"]
    runs.append(("Python loops over beams x actions (authors' structure)", loop, a["loop_repeats"], None, renders))
    l0 = load()
    times = timed_rounds([(name, call, n) for name, call, n, _, _ in runs])
    l1 = load()
    for name, _, _, compile_s, views in runs:
        best, med, cpu = times[name]
        rows.append(dict(search=name, compile_s=compile_s, best_s=best, median_s=med, cpu_s=cpu, views=views,
                         load=f"{l0} / {l1}"))

    print()
    print("| search | compile (s) | latency best (s) | latency median (s) | CPU best (s) | views rendered | "
          "load (1 min) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        comp = "-" if r["compile_s"] is None else f"{r['compile_s']:.1f}"
        print(f"| {r['search']} | {comp} | {r['best_s']:.2f} | {r['median_s']:.2f} | {r['cpu_s']:.2f} | "
              f"{r['views']} | {r['load']} |")
    print()
    print("\n".join(memory))
    print()
    for r in rows[:-1]:
        r["ratio_wall"], r["ratio_cpu"] = rows[-1]["best_s"] / r["best_s"], rows[-1]["cpu_s"] / r["cpu_s"]
        print(f"ratio python-loop / {r['search']}: {r['ratio_wall']:.2f}x wall, {r['ratio_cpu']:.2f}x CPU")
    for name, plan in plans.items():
        same = list(np.asarray(plan.actions)) == loop_actions
        print(f"same plan as the loops ({name}): {same}  (value {float(plan.value):.3f} vs {loop_value:.3f})")
    first = plans[variants[0][0]]
    reused = plans[variants[2][0]]
    print(f"same plan, bit for bit, with the view cache reused ({variants[2][0]}): "
          f"{jax.tree_util.tree_all(jax.tree_util.tree_map(np.array_equal, first, reused))}")
    for name, plan in list(plans.items())[1:]:
        if "shared" in name:  # another device count compiles another program: gains may differ in the last bit
            same = np.array_equal(np.asarray(first.beam_actions), np.asarray(plan.beam_actions))
            diff = float(np.max(np.abs(np.asarray(first.beam_gains) - np.asarray(plan.beam_gains))))
            print(f"same beams as the one-device plan ({name}): {same}; largest gain difference {diff:.2g}")
    print(f"plan actions: {np.asarray(first.actions).tolist()}")
    for r in rows:
        r.update(section="planner", device=f"{dev.platform} {dev.device_kind}")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--scene", default=PLANNER_DEFAULTS["scene"])
    ap.add_argument("--n-gaussians", type=int, default=PLANNER_DEFAULTS["n_gaussians"])
    ap.add_argument("--height", type=int, default=PLANNER_DEFAULTS["height"])
    ap.add_argument("--width", type=int, default=PLANNER_DEFAULTS["width"])
    ap.add_argument("--beams", type=int, default=PLANNER_DEFAULTS["beams"])
    ap.add_argument("--horizon", type=int, default=PLANNER_DEFAULTS["horizon"])
    ap.add_argument("--repeats", dest="planner_repeats", type=int, default=PLANNER_DEFAULTS["planner_repeats"])
    ap.add_argument("--loop-repeats", type=int, default=PLANNER_DEFAULTS["loop_repeats"])
    ap.add_argument("--mode", default=None, help="renderer mode (default: render's default)")
    ap.add_argument("--start", type=int, default=0, help="index of the scene start pose")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="JAX CPU devices (config.use_host_devices; default: one per core, as the CLI)")
    args = ap.parse_args()
    from magijax.config import use_host_devices

    use_host_devices(args.host_devices)  # before JAX starts its CPU backend
    bench_planner(args)


if __name__ == "__main__":
    main()
