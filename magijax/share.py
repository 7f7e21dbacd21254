"""Sharing a loop's iterations out among the devices of a mesh axis, inside `jax.shard_map`.

A single episode on a CPU split into host devices (`config.use_host_devices`) runs replicated over the
'views' axis of its mesh (`explore.episode_mesh`): every device holds the same state and computes the same
step. The loops whose iterations are independent (the search's renders, `planner.map_compacted`; the
occupancy query's chunks, `occupancy.model.predict_logits`; the online training step's parts,
`occupancy.train.make_online_train_step`) are shared out with `share_out`: device d does
iterations d, d + D, ... and the results are gathered over the axis, so every device ends with all of them.
Each iteration is the same computation wherever it runs: the result equals the same program without the
sharing on the same devices, bit for bit (tests/test_share.py). (Against one device the gains of a search
can differ in the last bit, as between any two device counts: docs/batching.md.)

The replicas must compute the same bits for the loops' trip counts to agree, so this is for CPUs
(`explore.view_lanes`). A shared loop goes through a `while_loop` with a per-device trip count, which
reverse-mode autodiff does not differentiate: share the loop of gradients (each iteration takes its own),
not a loop that a gradient would go through.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def axis_devices(axis: str | None) -> int:
    """The size of the mesh axis ``axis`` (1 for None); only inside `jax.shard_map` over that axis."""
    return 1 if axis is None else int(jax.lax.axis_size(axis))


def replicated(fn, mesh):
    """``fn`` under `jax.shard_map` over ``mesh`` with every input and output replicated (each device gets
    the same inputs and returns the same outputs): how a function whose loops are shared over one of the
    mesh's axes runs outside an episode. ``check_vma`` is off: the gathered results of `share_out` are the
    same on every device, which the type system cannot see."""
    rep = jax.sharding.PartitionSpec()
    return jax.shard_map(fn, mesh=mesh, in_specs=rep, out_specs=rep, check_vma=False)


def share_out(fn, n, size: int, axis: str):
    """``fn(i)`` for the iterations ``i < n`` among ``size`` (static; ``n <= size`` may be traced), shared out
    among the devices of the mesh axis ``axis``: device d computes ``i = d, d + D, ...`` in a
    `lax.fori_loop` with a run-time trip count, and the results are gathered (`lax.all_gather`) into the
    pytree of ``[size, ...]`` arrays that every device returns (rows ``i >= n`` hold zeros). ``fn`` takes a
    traced int32 and must give the same shapes for every ``i``."""
    devices = axis_devices(axis)
    d = jax.lax.axis_index(axis)
    rounds = -(-size // devices)
    shapes = jax.eval_shape(fn, jnp.int32(0))
    buf = jax.tree_util.tree_map(lambda x: jnp.zeros((rounds,) + x.shape, x.dtype), shapes)

    def body(j, buf):
        return jax.tree_util.tree_map(lambda b, o: b.at[j].set(o), buf, fn(j * devices + d))

    mine = (jnp.maximum(n - d, 0) + devices - 1) // devices  # this device's iterations
    buf = jax.lax.fori_loop(0, mine, body, buf)
    # [D, rounds, ...] -> [rounds * D, ...]: iteration j * D + d is round j of device d
    return jax.tree_util.tree_map(
        lambda x: jnp.swapaxes(jax.lax.all_gather(x, axis), 0, 1).reshape((-1,) + x.shape[1:])[:size], buf)
