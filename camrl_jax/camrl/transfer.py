"""The transfer matrix's neighbours: flattened task weights, similarity measures, adding a task.

`B` (`[T, T]`, `B_st` = weight of basis `w_s` in representing `w_t`) starts as the identity
(Algorithm 1). Similarities feed `term4` of Eq. 15 (SPEC section 7); `add_task` extends every
stacked leaf and `B` as SPEC section 8 says.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from jax.flatten_util import ravel_pytree

from camrl_jax.config import SIMILARITIES


def flatten_tasks(stacked) -> jax.Array:
    """A `[T, ...]`-stacked pytree -> `[T, P]`, one flat parameter vector per task."""
    return jax.vmap(lambda tree: ravel_pytree(tree)[0])(stacked)


def cosine_similarity(weights: jax.Array) -> jax.Array:
    """`[T, P] -> [T, T]` cosine similarity of the tasks' parameter vectors."""
    unit = weights / (jnp.linalg.norm(weights, axis=1, keepdims=True) + 1e-12)
    return unit @ unit.T


def first_layer_embedding(actor_params, states: jax.Array) -> jax.Array:
    """The actor's first hidden layer `relu(s K + c)` of one task: `states [M, o] -> [M, h]`."""
    dense = actor_params["params"]["MLP_0"]["Dense_0"]
    return jax.nn.relu(states @ dense["kernel"] + dense["bias"])


def embedding_similarity(stacked_actor_params, states: jax.Array) -> jax.Array:
    """Negative embedding distance `-sqrt(mean_m ||e_j(s_m) - e_t(s_m)||^2)`: `[T, T]`.

    `states [M, o]` are the same M (paper: 100) states for every task, drawn from the replay
    buffer (SPEC section 7, the paper's remark on similarity measures).
    """
    emb = jax.vmap(first_layer_embedding, in_axes=(0, None))(stacked_actor_params, states)
    diff = emb[:, None] - emb[None, :]  # [T, T, M, h]
    return -jnp.sqrt(jnp.mean(jnp.sum(diff**2, axis=-1), axis=-1))


def similarity(kind: str, agents, states: jax.Array | None = None) -> jax.Array:
    """`sim [T, T]` by `kind` (one of SIMILARITIES): critic cosine (the paper's choice),
    actor cosine, or negative embedding distance over `states` (needed for 'embedding')."""
    if kind == "critic_cosine":
        return cosine_similarity(flatten_tasks(agents.critic_params))
    if kind == "actor_cosine":
        return cosine_similarity(flatten_tasks(agents.actor_params))
    if kind == "embedding":
        return embedding_similarity(agents.actor_params, states)
    raise ValueError(f"unknown similarity {kind!r}; valid choices: {', '.join(SIMILARITIES)}")


def add_task_to_stack(stacked, new):
    """Append one task's tree `new` (leaves without the task axis) to a `[T, ...]` tree."""
    return jax.tree.map(lambda xs, x: jnp.concatenate([xs, x[None]], axis=0), stacked, new)


def add_task_to_transfer(transfer: jax.Array) -> jax.Array:
    """`B -> [[B, 0], [0, 1]]` (SPEC section 8): existing rows are untouched."""
    num_tasks = transfer.shape[0]
    grown = jnp.zeros((num_tasks + 1, num_tasks + 1), transfer.dtype)
    return grown.at[:num_tasks, :num_tasks].set(transfer).at[num_tasks, num_tasks].set(1.0)


def add_task_to_performance(performance: jax.Array) -> jax.Array:
    """Mutual-evaluation scores `[T, T] -> [T+1, T+1]`; the new row and column are unmeasured."""
    num_tasks = performance.shape[0]
    grown = jnp.full((num_tasks + 1, num_tasks + 1), jnp.nan, performance.dtype)
    return grown.at[:num_tasks, :num_tasks].set(performance)
