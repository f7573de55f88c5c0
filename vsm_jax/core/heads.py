"""Small heads on the self-model's frozen kinematic features: a two-layer MLP (F -> H -> out)
with standardised inputs and outputs. Task 2's end-effector head and the frame head of an
attached part are both this function; training them lives in `planning.ee_head`."""

from __future__ import annotations

import jax.numpy as jnp

ACTIVATIONS = {"sin": jnp.sin, "tanh": jnp.tanh}


def hidden(head: dict, x_std):
    act = ACTIVATIONS[head.get("activation", "tanh")]
    return act(head.get("omega", 1.0) * (x_std @ head["w1"] + head["b1"]))


def apply_head(head: dict, k):
    """Features f32[F] -> the head's output (metres for position heads; smooth: the planners
    take its gradient). Heads saved before `activation`/`omega` existed are tanh with omega 1."""
    h = hidden(head, (k - head["x_mean"]) / head["x_std"])
    return (h @ head["w2"] + head["b2"]) * head["y_std"] + head["y_mean"]
