"""One update-step factory: training, damage recovery and part fitting all step through it.

As Brax's `gradient_update_fn`: a loss function and an optax optimizer in, a pure
`step(state, *args) -> (state, metrics)` out; `scan_steps` runs several of them in one
`lax.scan` so the host launches a call per `length` steps. jit stays with the caller.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import flax
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    params: Any  # the pytree the loss reads (what moves: all of it, or params[train_key])
    opt_state: Any  # the optimizer's state of what moves
    step: jax.Array  # int32, optimizer steps taken
    rng: jax.Array  # PRNG key, split once per step


def init_state(params, optimizer, rng, train_key: str | None = None) -> TrainState:
    """A TrainState at step 0 with the optimizer initialised on what moves."""
    trained = params if train_key is None else params[train_key]
    return TrainState(params, optimizer.init(trained), jnp.zeros((), jnp.int32), rng)


def make_update_step(
    loss_fn: Callable,
    optimizer: optax.GradientTransformation,
    *,
    has_aux: bool = False,
    train_key: str | None = None,
    grad_mask=None,
    grad_norm: bool = False,
) -> Callable:
    """`step(state, *args) -> (state, metrics)`: one optimizer step of `loss_fn`.

    loss_fn(params, key, *args) -> loss, or (loss, aux dict) with `has_aux`; `key` is a fresh
    PRNG key split from `state.rng` (the batch is drawn inside the loss, on the device).
    `train_key`: only params[train_key] is differentiated and updated (e.g. the network's
    weights, not its normalisation). `grad_mask`: a 0/1 pytree like what moves, multiplied
    into the gradient (frozen layers, a clamped joint's input row). metrics: {"loss", **aux}
    and "grad_norm" (of the masked gradient) when asked."""

    def step(state: TrainState, *args):
        rng, key = jax.random.split(state.rng)
        params = state.params

        def objective(trained):
            full = trained if train_key is None else {**params, train_key: trained}
            return loss_fn(full, key, *args)

        trained = params if train_key is None else params[train_key]
        out, grads = jax.value_and_grad(objective, has_aux=has_aux)(trained)
        loss, aux = out if has_aux else (out, {})
        if grad_mask is not None:
            grads = jax.tree_util.tree_map(jnp.multiply, grads, grad_mask)
        metrics = {"loss": loss, **aux}
        if grad_norm:
            metrics["grad_norm"] = optax.tree.norm(grads)
        updates, opt_state = optimizer.update(grads, state.opt_state, trained)
        trained = optax.apply_updates(trained, updates)
        new_params = trained if train_key is None else {**params, train_key: trained}
        new = state.replace(params=new_params, opt_state=opt_state, step=state.step + 1, rng=rng)
        return new, metrics

    return step


def scan_steps(step: Callable, length: int, unroll: int = 1) -> Callable:
    """`multi(state, *args) -> (state, metrics)`: `length` steps in one lax.scan, the same
    args every step; metrics stacked per step (a leading axis of `length`). unroll: steps a
    loop iteration (lax.scan's unroll)."""

    def multi(state, *args):
        return jax.lax.scan(
            lambda s, _: step(s, *args), state, None, length=int(length), unroll=int(unroll)
        )

    return multi
