"""Math that is safe where gradients flow."""

from __future__ import annotations

import jax.numpy as jnp


def safe_norm(x, axis=-1):
    """linalg.norm(x) along `axis` that is safe for gradients at 0 (its gradient there is 0,
    not NaN): the double `where` keeps sqrt's infinite derivative out of reverse-mode AD."""
    sq = jnp.sum(x * x, axis=axis)
    ok = sq > 1e-20
    return jnp.where(ok, jnp.sqrt(jnp.where(ok, sq, 1.0)), 0.0)
