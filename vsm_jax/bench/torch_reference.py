"""The paper's recipe in PyTorch, written from its description, as the baseline our step is
timed against (README Speed; DESIGN.md "The method in facts").

Network: coordinate net = 1 sine layer 3 -> 128; kinematic net = 4 sine layers J -> 128 x 4;
their outputs concatenated per point (256) through 3 sine layers 256 -> 256 and a linear
256 -> 1. sin(omega0 (W x + b)), omega0 = 30; SIREN init: first layers U(+-1/fan_in), the
others U(+-sqrt(6/fan_in)/omega0), biases PyTorch's default U(+-1/sqrt(fan_in)). 248,321
parameters for J = 4.

Loss: SIREN's SDF boundary-value loss: on-surface |f| x 3e3, 1 - cos(grad_x f, n) x 1e2,
off-surface exp(-100 |f|) x 1e2, | |grad_x f| - 1 | on all points x 5e1; grad_x f through
`torch.autograd.grad(create_graph=True)` and the parameter gradient by differentiating that,
as the paper's code does. Each term is the mean over its own points (SIREN's code takes
masked means over all points, i.e. half of these at equal counts; the same arithmetic). Adam,
lr 5e-5. Inputs are in the network's normalised units (positions in [-1, 1], angles / pi).

torch is imported on first use only: it is not a dependency of vsm_jax.
"""

from __future__ import annotations

import dataclasses
import math

WEIGHTS = {"surface": 3e3, "normal": 1e2, "offsurface": 1e2, "eikonal": 5e1}


@dataclasses.dataclass(frozen=True)
class RefConfig:
    num_joints: int = 4
    coord_width: int = 128
    kin_width: int = 128
    kin_layers: int = 4
    head_width: int = 256
    head_layers: int = 3
    omega0: float = 30.0
    kin_omega0: float | None = None  # the kinematic branch's own frequency (None: omega0)
    offsurface_alpha: float = 100.0


def _torch():
    try:
        import torch
    except ImportError as e:  # a user mistake, not a bug: say what is missing
        raise ImportError("the PyTorch reference needs torch (pip install torch)") from e
    return torch


def make_model(cfg: RefConfig = RefConfig(), device="cpu", seed: int = 0):
    """The paper's network as a torch.nn.Module: model(x (B, N, 3), a (B, J)) -> f (B, N)."""
    torch = _torch()
    nn = torch.nn

    class SineLayer(nn.Module):
        def __init__(self, fan_in, fan_out, first, omega0):
            super().__init__()
            self.omega0 = float(omega0)
            self.linear = nn.Linear(fan_in, fan_out)  # bias: PyTorch's U(+-1/sqrt(fan_in))
            bound = 1.0 / fan_in if first else math.sqrt(6.0 / fan_in) / omega0
            with torch.no_grad():
                self.linear.weight.uniform_(-bound, bound)

        def forward(self, x):
            return torch.sin(self.omega0 * self.linear(x))

    class SelfModel(nn.Module):
        def __init__(self, c: RefConfig):
            super().__init__()
            kw = c.omega0 if c.kin_omega0 is None else c.kin_omega0
            self.coord = SineLayer(3, c.coord_width, True, c.omega0)
            widths = [c.num_joints] + [c.kin_width] * c.kin_layers
            self.kin = nn.Sequential(
                *[SineLayer(widths[i], widths[i + 1], i == 0, kw) for i in range(c.kin_layers)]
            )
            cat = c.coord_width + c.kin_width
            self.head = nn.Sequential(
                *[
                    SineLayer(cat if i == 0 else c.head_width, c.head_width, False, c.omega0)
                    for i in range(c.head_layers)
                ]
            )
            self.out = nn.Linear(c.head_width, 1)
            bound = math.sqrt(6.0 / c.head_width) / c.omega0
            with torch.no_grad():
                self.out.weight.uniform_(-bound, bound)

        def forward(self, x, a):
            c = self.coord(x)
            k = self.kin(a)
            # the paper's code concatenates the pose's features to every point
            h = torch.cat([c, k[:, None, :].expand(-1, x.shape[1], -1)], dim=-1)
            return self.out(self.head(h))[..., 0]

    torch.manual_seed(seed)
    return SelfModel(cfg).to(device)


def num_params(model) -> int:
    return int(sum(p.numel() for p in model.parameters()))


def load_jax_params(model, params: dict) -> None:
    """Copies a vsm_jax self-model's weights (`params["net"]`, the same architecture) into
    the torch model, for cross-checks. Flax kernels are (in, out), torch weights (out, in);
    the first head layer's rows are [coordinate features, kinematic features] in both."""
    torch = _torch()
    import numpy as np

    net = params["net"]
    layers = [("coord_0", model.coord.linear)]
    layers += [(f"kin_{i}", layer.linear) for i, layer in enumerate(model.kin)]
    layers += [(f"head_{i}", layer.linear) for i, layer in enumerate(model.head)]
    layers += [("out", model.out)]
    if len(layers) != len(net):
        raise ValueError(f"the torch model has {len(layers)} layers, params {len(net)}")
    with torch.no_grad():
        for name, lin in layers:
            w = np.array(net[name]["kernel"], np.float32).T.copy()
            b = np.array(net[name]["bias"], np.float32)
            if tuple(lin.weight.shape) != w.shape:
                raise ValueError(f"{name}: torch {tuple(lin.weight.shape)} vs params {w.shape}")
            lin.weight.copy_(torch.from_numpy(w))
            lin.bias.copy_(torch.from_numpy(b))


def loss_terms(model, batch: dict, cfg: RefConfig = RefConfig()):
    """Unweighted SIREN SDF terms over a batch: qpos (B, J), surf_x, surf_n (B, S, 3), free_x
    (B, F, 3), all normalised. Returns (terms dict of scalars, f (B, S+F), grad (B, S+F, 3))."""
    torch = _torch()
    S = batch["surf_x"].shape[1]
    x = torch.cat([batch["surf_x"], batch["free_x"]], dim=1).requires_grad_(True)
    f = model(x, batch["qpos"])
    (g,) = torch.autograd.grad(f, x, torch.ones_like(f), create_graph=True)
    gs = g[:, :S]
    cos = torch.nn.functional.cosine_similarity(gs, batch["surf_n"], dim=-1)
    terms = {
        "surface": f[:, :S].abs().mean(),
        "normal": (1.0 - cos).mean(),
        "offsurface": torch.exp(-cfg.offsurface_alpha * f[:, S:].abs()).mean(),
        "eikonal": (g.norm(dim=-1) - 1.0).abs().mean(),
    }
    return terms, f, g


def total_loss(terms: dict, weights: dict = WEIGHTS):
    return sum(weights[k] * v for k, v in terms.items())


def make_train_step(model, lr: float = 5e-5, cfg: RefConfig = RefConfig()):
    """step(batch) -> loss tensor (not synchronised): one Adam step of the paper's loss."""
    torch = _torch()
    opt = torch.optim.Adam(model.parameters(), lr=lr)

    def step(batch):
        opt.zero_grad(set_to_none=True)
        terms, _, _ = loss_terms(model, batch, cfg)
        loss = total_loss(terms)
        loss.backward()
        opt.step()
        return loss.detach()

    return step


def random_batch(poses: int, points: int, num_joints: int = 4, device="cpu", seed: int = 0):
    """A batch of the paper's shape with random content (timing only): `points` surface
    points with unit normals and as many uniform points per pose, normalised units."""
    torch = _torch()
    g = torch.Generator().manual_seed(seed)

    def u(*shape):
        return (2.0 * torch.rand(*shape, generator=g) - 1.0).to(device)

    n = torch.randn(poses, points, 3, generator=g)
    return {
        "qpos": u(poses, num_joints),
        "surf_x": 0.6 * u(poses, points, 3),
        "surf_n": (n / n.norm(dim=-1, keepdim=True)).to(device),
        "free_x": u(poses, points, 3),
    }
