"""Adam (Kingma & Ba, 2015) on a pytree, for the small training loops of the learned scorer and the ranker."""

from __future__ import annotations

import jax
import jax.numpy as jnp


def adam_init(params):
    """The optimizer state (first moments, second moments, step) of a parameter pytree."""
    zero = jax.tree_util.tree_map(jnp.zeros_like, params)
    return zero, zero, 0


def adam_update(grads, state, lr, b1=0.9, b2=0.999, eps=1e-8):
    """(updates to add to the parameters, new state) for `grads` and learning rate `lr`."""
    m, v, step = state
    step = step + 1
    m = jax.tree_util.tree_map(lambda a, g: b1 * a + (1 - b1) * g, m, grads)
    v = jax.tree_util.tree_map(lambda a, g: b2 * a + (1 - b2) * g * g, v, grads)
    upd = jax.tree_util.tree_map(lambda a, b: -lr * (a / (1 - b1 ** step)) / (jnp.sqrt(b / (1 - b2 ** step)) + eps),
                                 m, v)
    return upd, (m, v, step)
