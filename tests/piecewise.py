"""Finite differences for piecewise-linear functions (ReLU6 networks)."""

from __future__ import annotations

from collections.abc import Callable

import jax.numpy as jnp


def one_sided_slopes(f: Callable, x: jnp.ndarray, at_x: float, index: tuple, h: float) -> tuple[float, float]:
    """(forward, backward) differences of scalar `f` at `x` along coordinate `index`, step `h`; `at_x` = f(x).

    A central difference whose step crosses a kink mixes two pieces' slopes; the gradient at `x` is the
    slope of the piece `x` lies on, so it must equal one of these two (unless kinks lie within `h` on both
    sides)."""
    e = jnp.zeros_like(x).at[index].set(h)
    return (float(f(x + e)) - at_x) / h, (at_x - float(f(x - e))) / h
