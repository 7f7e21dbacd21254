"""Where the time of one magician episode step goes, on this machine.

    python experiments/step_profile.py [--scene castle_60m] [--steps 100] [--start 0] [--at 10,30,50,70,90]
        [--repeats 3] [--label NAME] [--json out.json]
    python experiments/step_profile.py --table before.json after.json   # the Markdown table of two runs

One episode (magician, the `cpu` preset with the default rules, learned occupancy, seed 0) runs as
`explore` runs it, and its per-step wall times give the headline: the mean step (sensor, coverage,
simulator and the device call) and the mean device call, over steps 1..steps (step 0 compiles). At the
steps ``--at`` the script keeps a copy of the agent's state and afterwards times each part of a step on
those states, each part jitted on its own (median of ``--repeats`` calls, averaged over the states):

- host: the sensor (`sensor.capture_depths`, both cameras in one embree call), the coverage metric
  (back-projection and `CoverageTracker.update`) and the simulator's collision test of a move;
- device: the map update (`occupancy.update_map`), the render and visibility of the real view
  (`gain.observe_view`), the two `mark_observed`, the imagined-map refresh split into the online
  training step and the occupancy query of the budget's proxies (`imagine.refresh`), and the beam search
  (`planner.make_plan_step`);
- the device call of the whole step (`explore._step`, one compiled program) on the same states, so that
  the parts can be checked against it (parts run apart lose the fusion across them).

The CPU is split into host devices as the CLI splits it (`config.use_host_devices`: one per core, or
``--host-devices``), so an episode alone shares its renders and query chunks out over them
(`explore.view_lanes`); the parts that do so (refresh, query, search) are timed the same way, on the
episode's own mesh. The search is timed on what the step searches: the proxies and the surface Gaussians
(`imagine.with_surface`), with the look-before-moving mask and the seen surface as obstacles
(`imagine.surface_obstacles`).

It only uses functions whose interface is older than this script, so it can time an older checkout too
(``PYTHONPATH=<checkout> python experiments/step_profile.py --label before``) and ``--table`` puts two runs
side by side. The 1-minute load average is recorded, because the machine may be shared.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

PARTS = [  # (key, what, host or device)
    ("sensor", "sensor: depth at both resolutions (embree)", "host"),
    ("coverage", "coverage metric: back-projection + tracker (fresh tracker, worst case)", "host"),
    ("simulator", "simulator: collision test of the move", "host"),
    ("update_map", "map update (surface buffer, carving)", "device"),
    ("observe_view", "render + visibility of the real view", "device"),
    ("mark_observed", "mark_observed x 2", "device"),
    ("online_step", "online training step (512 samples)", "device"),
    ("query", "occupancy query of the budget (2048 proxies)", "device"),
    ("refresh", "imagined-map refresh (training + query + rules)", "device"),
    ("search", "beam search N_b = N_d = 10 (proxies + surface Gaussians)", "device"),
    ("device_step", "the whole device call (explore._step)", "device"),
]


def median_time(fn, repeats: int) -> float:
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t)
    return float(np.median(times))


def run(args) -> dict:
    import importlib

    E = importlib.import_module("magijax.explore")  # the module (the package exports the function)
    from magijax import imagine
    from magijax.config import resolve
    from magijax.gain import mark_observed, observe_view
    from magijax.occupancy.mapping import update_map
    from magijax.planner import PlannerConfig, PlanState, make_plan_step
    from magijax.scene import load_scene
    from magijax.sensor import backproject_each, capture_depths, segment_hits_mesh
    from magijax.splat import render_stats

    scene = load_scene(args.scene)
    at = sorted(set(args.at))
    kept: dict[int, tuple] = {}
    calls = {"t": 0}
    original = E._step

    def keeping_step(st, mesh, decide, agents, tasks, c2w, depth, bumped, *caches):
        t = calls["t"]
        calls["t"] += 1
        if t in at:  # a host copy before the call (the agents' buffers are donated to it; so are the view
            # caches of newer checkouts, whose contents no step reads)
            kept[t] = (st, mesh, jax.device_get(decide), jax.device_get(agents), jax.device_get(tasks),
                       np.asarray(c2w), np.asarray(depth), np.asarray(bumped), jax.device_get(caches))
        return original(st, mesh, decide, agents, tasks, c2w, depth, bumped, *caches)

    E._step = keeping_step
    try:
        t0 = time.perf_counter()
        ep = E.explore(scene, "magician", steps=args.steps, seed=0, start=args.start, progress=True)
        episode_s = time.perf_counter() - t0
    finally:
        E._step = original
    load_episode = os.getloadavg()[0]
    steps = slice(1, args.steps)  # step 0 compiles; the last step observes only
    out = {"label": args.label, "scene": args.scene, "start": args.start, "steps": args.steps,
           "final_coverage": ep.final_coverage, "auc": ep.auc,
           "episode_wall_s": episode_s, "compile_s": ep.compile_s,
           "step_mean_s": float(np.mean(ep.step_s[steps])), "device_call_mean_s": float(np.mean(ep.plan_s[steps])),
           "host_mean_s": float(np.mean(ep.step_s[steps] - ep.plan_s[steps])),
           "load_episode": load_episode, "states": at, "parts": {},
           "step_s": [round(float(x), 4) for x in ep.step_s], "plan_s": [round(float(x), 4) for x in ep.plan_s]}
    cfg = resolve("cpu")
    out["host_devices"] = jax.local_device_count()
    cam_s = E.Camera.from_fov(cfg.sensor_height, cfg.sensor_width, cfg.fov_y_deg)
    tracker0 = E.CoverageTracker.for_scene(scene, n=cfg.n_samples, seed=0)
    parts = {k: [] for k, _, _ in PARTS}
    for t in at:
        st, mesh, decide, agents, tasks, c2w, depth, bumped, caches = kept[t]
        shared = getattr(st, "view_axis", None) is not None

        def on_mesh(fn):  # the episode's mesh when it shares its loops out (every device gets the same input)
            return jax.jit(importlib.import_module("magijax.share").replicated(fn, mesh) if shared else fn)
        agent = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), agents)
        task = jax.tree_util.tree_map(lambda x: jnp.asarray(x[0]), tasks)
        pose = np.asarray(c2w[0])
        # host parts
        parts["sensor"].append(median_time(lambda: capture_depths(scene, (cam_s, st.cam), pose[None]), args.repeats))
        depth_s = capture_depths(scene, (cam_s, st.cam), pose[None])[0]

        def coverage():  # a fresh tracker: every sample still uncovered, the worst case
            tr = copy.deepcopy(tracker0)
            return tr.update(backproject_each(cam_s, pose[None], depth_s)[0])
        parts["coverage"].append(median_time(coverage, args.repeats))
        p0 = np.asarray(task.space.position(agent.pose), np.float64)
        p1 = p0 + np.array([0.25 * scene.scale / 4, 0.0, 0.0])
        parts["simulator"].append(median_time(lambda: segment_hits_mesh(scene, p0[None], p1[None], 0.1), args.repeats))
        # device parts, each jitted alone on this state
        g, belief, d_p = agent.gaussians, agent.belief, jnp.asarray(depth[0])
        upd = jax.jit(lambda m: update_map(m, st.cam, jnp.asarray(pose), d_p, g.means, task.tolerance, task.max_range))
        parts["update_map"].append(median_time(lambda: upd(belief.map), args.repeats))
        obs = jax.jit(lambda g: observe_view(g, st.cam, jnp.asarray(pose), mode=st.mode or "fast"))
        parts["observe_view"].append(median_time(lambda: obs(g), args.repeats))
        r_depth = obs(g)[0].depth
        mark = jax.jit(lambda g: mark_observed(g.replace(novelty=mark_observed(g, st.cam, jnp.asarray(pose), r_depth,
                                                                             task.tolerance)),
                                               st.cam, jnp.asarray(pose), d_p, task.tolerance))
        parts["mark_observed"].append(median_time(lambda: mark(g), args.repeats))
        key = jax.random.PRNGKey(t)
        refresh = on_mesh(lambda g, b, k: imagine.refresh(st.rules, g, b, k))
        parts["refresh"].append(median_time(lambda: refresh(g, belief, key), args.repeats))
        no_train = dataclasses.replace(st.rules, online_lr=0.0)
        refresh0 = on_mesh(lambda g, b, k: imagine.refresh(no_train, g, b.replace(opt_state=None), k))
        t_query_rules = median_time(lambda: refresh0(g, belief, key), args.repeats)
        parts["online_step"].append(parts["refresh"][-1] - t_query_rules)
        backend = st.rules.backend
        rows = jnp.arange(min(st.rules.budget or g.means.shape[0], g.means.shape[0]), dtype=jnp.int32)
        query = on_mesh(lambda p, m: backend.query_rows(p, m, g.means, rows))
        parts["query"].append(median_time(lambda: query(belief.params, belief.map), args.repeats))
        extra = {"view_axis": st.view_axis} if shared else {}
        config = PlannerConfig(cam=st.cam, space=task.space, d_th=task.d_th, tolerance=task.tolerance,
                               safety_radius=task.safety, max_beams=st.max_beams, max_horizon=st.max_horizon,
                               mode=st.mode, **extra)
        g_ref, b_ref = refresh(g, belief, key)
        drawn, block = g_ref, None
        if hasattr(imagine, "with_surface"):  # what the step's search draws (older checkouts: the proxies)
            drawn = imagine.with_surface(st.rules, g_ref, b_ref.map)
            if hasattr(E, "blocking"):
                block = E.blocking(agent, task)
                block = jnp.concatenate([block, jnp.zeros(drawn.opacity.shape[0] - block.shape[0], bool)])
        kw = {"blocking": block} if block is not None else {}
        if hasattr(imagine, "surface_obstacles"):  # the surface buffer as obstacles (newer checkouts)
            obstacles = imagine.surface_obstacles(st.rules, b_ref.map)
            if obstacles is not None:
                kw["obstacles"] = obstacles
        state = PlanState.create(config, drawn, agent.pose, n_beams=task.n_beams, horizon=task.horizon,
                                 refused=agent.refused, flown=agent.flown, **kw)
        search = on_mesh(make_plan_step(config))
        parts["search"].append(median_time(lambda: search(state), args.repeats))
        plan = search(state)
        out.setdefault("search_views", []).append(int(plan.n_views))
        stats = jax.vmap(lambda c: render_stats(drawn, st.cam, c))(jnp.asarray(plan.c2w))
        out.setdefault("cells_per_view", []).append(float(np.mean(np.asarray(stats.blocks) * 16)))

        held = [jax.device_put(caches, caches and jax.sharding.NamedSharding(
            mesh, jax.sharding.PartitionSpec(E.BATCH_AXIS)))]

        def device_step():  # the agents' buffers are donated: a fresh device copy per call; the view caches
            # (donated too) go from each call to the next, as in the episode
            out = E._step(st, mesh, jnp.asarray(decide), jax.device_put(agents), tasks, jnp.asarray(c2w),
                          jnp.asarray(depth), jnp.asarray(bumped), *held[0])
            if held[0]:
                held[0] = (out[2],)
            return out
        parts["device_step"].append(median_time(device_step, args.repeats))
    out["parts"] = {k: float(np.mean(v)) for k, v in parts.items()}
    out["load_parts"] = os.getloadavg()[0]
    dev = jax.devices()[0]
    out["machine"] = (f"{platform.processor() or platform.machine()} {os.cpu_count()} cores, {dev.platform}, "
                      f"jax {jax.__version__}")
    return out


def table(runs: list[dict]) -> str:
    """Markdown: one column per run (ms), the last column the ratio first / last."""
    head = "| part | where | " + " | ".join(f"{r['label']} (ms)" for r in runs)
    head += " | ratio |" if len(runs) > 1 else " |"
    lines = [head, "|" + "---|" * (len(runs) + 2 + (len(runs) > 1))]
    for key, what, where in PARTS:
        vals = [1e3 * r["parts"][key] for r in runs]
        ratio = f" {vals[0] / vals[-1]:.1f}x |" if len(runs) > 1 and vals[-1] > 0 else (" - |" if len(runs) > 1 else "")
        lines.append(f"| {what} | {where} | " + " | ".join(f"{v:.1f}" for v in vals) + " |" + ratio)
    for key, what in (("step_mean_s", "**episode step, mean of steps 1-99** (host + device call)"),
                      ("device_call_mean_s", "device call per step, mean"), ("host_mean_s", "host per step, mean")):
        vals = [1e3 * r[key] for r in runs]
        ratio = f" {vals[0] / vals[-1]:.1f}x |" if len(runs) > 1 else ""
        lines.append(f"| {what} | episode | " + " | ".join(f"{v:.0f}" for v in vals) + " |" + ratio)
    lines.append("| views rendered per search / cells per planned view | state | " + " | ".join(
        f"{np.mean(r['search_views']):.0f} / {np.mean(r['cells_per_view']) / 1e3:.0f}k" for r in runs) + " |"
        + (" |" if len(runs) > 1 else ""))
    lines.append("| host devices (JAX CPU devices) | state | " + " | ".join(
        str(r.get("host_devices", 1)) for r in runs) + " |" + (" |" if len(runs) > 1 else ""))
    lines.append("| final coverage / AUC | episode | " + " | ".join(
        f"{r['final_coverage']:.3f} / {r['auc']:.3f}" for r in runs) + " |" + (" |" if len(runs) > 1 else ""))
    return "\n".join(lines)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--scene", default="castle_60m")
    ap.add_argument("--steps", type=int, default=100)
    ap.add_argument("--start", type=int, default=0)
    ap.add_argument("--at", default="10,30,50,70,90", help="steps whose state is kept and profiled")
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--label", default="this checkout")
    ap.add_argument("--json", default=None, help="write the result here")
    ap.add_argument("--table", nargs="+", default=None, metavar="JSON", help="print the table of earlier runs")
    ap.add_argument("--host-devices", type=int, default=None,
                    help="JAX CPU devices (config.use_host_devices; default: one per core, as the CLI)")
    args = ap.parse_args(argv)
    if args.table:
        print(table([json.loads(open(p).read()) for p in args.table]))
        return
    from magijax.config import use_host_devices

    use_host_devices(args.host_devices)  # before JAX starts its CPU backend
    args.at = [int(x) for x in args.at.split(",") if x]
    if any(not 0 < t < args.steps for t in args.at):
        ap.error(f"--at steps must lie in (0, {args.steps})")
    res = run(args)
    print(json.dumps({k: v for k, v in res.items() if k != "parts"}, indent=1))
    print(table([res]))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(res, f, indent=1)


if __name__ == "__main__":
    main()
