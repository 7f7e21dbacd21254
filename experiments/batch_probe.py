"""Can a batch of episodes share one device call of the planning step and stay bit-identical to solo runs?

    python experiments/batch_probe.py [--preset tiny] [--occupancy learned] [--episodes 2] [--scene castle_60m]

B magician episodes of one scene (seeds 0 .. B-1, start = seed) take their first view; then the episode's
compiled planning step (`explore._plan`: imagined-map refresh with the online step, then the beam search)
runs (a) once per episode, as `explore` does, (b) once for the whole batch with `jax.vmap` over the
episodes, (c) once for the whole batch with `jax.lax.map` (the episodes one after another inside one
program; `explore_batch` now runs the latter). It prints, per batched form, whether each episode's plan (actions, gains), opacities and trained
parameters equal the solo run bit for bit (else the largest difference), and the wall time of one call of
each form after its compile, against the B solo calls in the same run. The episodes must share a pose-grid
shape (the grid shape is static in the action space).
"""

from __future__ import annotations

import argparse
import os
import platform
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

import magijax.explore  # noqa: F401  (the module; `magijax.explore` the attribute is the function)
from magijax.config import resolve
from magijax.scene import load_scene
from magijax.sensor import capture_depth

E = sys.modules["magijax.explore"]
observe = jax.jit(E.observe_view, static_argnums=0)


def first_views(scene, cfg, n):
    setups, agents, keys = [], [], []
    for seed in range(n):
        s = E._setup(scene, cfg, "magician", seed)
        a = s.agent
        c2w = np.asarray(s.task.space.c2w(a.pose))
        depth = capture_depth(scene, s.statics.cam, c2w)
        a = observe(s.statics, a, s.task, jnp.asarray(c2w), jnp.asarray(depth))
        setups.append(s)
        agents.append(a)
        keys.append(jax.random.split(jax.random.PRNGKey(seed))[1])
    return setups, agents, keys


def timed(fn, *args):
    t = time.perf_counter()
    out = jax.block_until_ready(fn(*args))
    return out, time.perf_counter() - t


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--preset", default="tiny")
    ap.add_argument("--occupancy", default="learned")
    ap.add_argument("--episodes", type=int, default=2)
    ap.add_argument("--scene", default="castle_60m")
    args = ap.parse_args()
    cfg = resolve(args.preset, occupancy=args.occupancy)
    scene = load_scene(args.scene)
    setups, agents, keys = first_views(scene, cfg, args.episodes)
    st = setups[0].statics
    plan = lambda a, task, k: E.plan(st, a, task, k)  # noqa: E731  the planning step of an episode
    solo_plan = jax.jit(plan)
    jax.block_until_ready([solo_plan(a, s.task, k) for s, a, k in zip(setups, agents, keys)])  # compile
    t = time.perf_counter()
    solo = [jax.block_until_ready(solo_plan(a, s.task, k)) for s, a, k in zip(setups, agents, keys)]
    solo_s = time.perf_counter() - t
    stack = lambda *xs: jax.tree_util.tree_map(lambda *y: jnp.stack(y), *xs)  # noqa: E731
    batch = (stack(*agents), stack(*[s.task for s in setups]), jnp.stack(keys))
    forms = {"vmap": jax.jit(jax.vmap(plan)),
             "lax.map": jax.jit(lambda A, T, K: jax.lax.map(lambda x: plan(*x), (A, T, K)))}
    print(f"{args.scene}, preset {args.preset}, occupancy {args.occupancy}, {args.episodes} episodes | "
          f"{platform.machine()} {os.cpu_count()} cores, jax {jax.__version__}, load {os.getloadavg()[0]:.2f}")
    print("| form | compile + first call s | one call s | B solo calls s | plans bit-equal | opacity | params |")
    print("|---|---|---|---|---|---|---|")
    for name, fn in forms.items():
        _, first = timed(fn, *batch)
        out, call = timed(fn, *batch)
        eq_plan, eq_op, eq_par = [], [], []
        for i, (ag, p) in enumerate(solo):
            bag, bp = jax.tree_util.tree_map(lambda x: x[i], out)
            eq_plan.append(np.array_equal(p.actions, bp.actions) and np.array_equal(p.gains, bp.gains))
            d = float(np.max(np.abs(np.asarray(ag.gaussians.opacity) - np.asarray(bag.gaussians.opacity))))
            eq_op.append(d)
            leaves = zip(jax.tree_util.tree_leaves(ag.belief.params), jax.tree_util.tree_leaves(bag.belief.params))
            eq_par.append(max((float(np.max(np.abs(np.asarray(x) - np.asarray(y)))) for x, y in leaves), default=0.0))
        print(f"| {name} | {first:.2f} | {call:.2f} | {solo_s:.2f} | {sum(eq_plan)} of {len(eq_plan)} | "
              f"max diff {max(eq_op):.2g} | max diff {max(eq_par):.2g} |")


if __name__ == "__main__":
    main()
