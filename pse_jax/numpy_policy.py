"""The exported greedy policy in numpy alone (no JAX). ``python -m pse_jax.export`` copies this
file into its folder as ``forward.py``; it imports nothing of ``pse_jax`` (``python forward.py``
checks that it runs).

    from forward import Policy
    policy = Policy(".")                    # this folder: weights.npz and policy.json
    carry = policy.initial_carry(B)         # B envs at once; zeros again at an episode's start
    carry, actions = policy(carry, obs)     # obs [B, N, d] float32 -> actions [B, N] or [B, N, a]

Observations of another shape, or holding NaN or inf, are refused with a ``ValueError`` naming
the expected shape.

The network is read from the weights: an MLP (``Torso_0``: a layer norm of the input when
``LayerNorm_0`` is there, then ``Dense_k`` layers with the activation), a GRU when ``ResetGRU_0``
is there (``nn.GRUCell``'s gates r, z, n), then a linear head ``Dense_0``; ``policy.json``'s
``numpy.output`` says how the head becomes actions: ``argmax``, ``clip`` to the action box
(a Gaussian policy's mean), ``tanh``, or ``grid`` (the argmax's row of ``action_grid``).
"""

import json
from pathlib import Path

import numpy as np

ACTIVATIONS = {"relu": lambda x: np.maximum(x, 0.0), "tanh": np.tanh}


def sigmoid(x):
    return 1.0 / (1.0 + np.exp(-x))


class Policy:
    def __init__(self, folder="."):
        folder = Path(folder)
        self.spec = json.loads((folder / "policy.json").read_text())["numpy"]
        with np.load(folder / "weights.npz") as w:
            self.w = {k: w[k].astype(np.float32) for k in w.files}
        self.act = ACTIVATIONS[self.spec["activation"]]
        self.layers = sorted(
            {k.split("/")[1] for k in self.w if k.startswith("Torso_0/Dense_")},
            key=lambda name: int(name.split("_")[1]),
        )
        self.gru = "ResetGRU_0/GRUCell_0/hr/kernel" in self.w

    def initial_carry(self, batch):
        return np.zeros([batch] + self.spec["carry_shape"], np.float32)

    def check(self, carry, obs):
        """``obs [B, N, d]`` as trained (``N`` agents of ``d`` features), finite, and a carry
        ``[B, ...]`` of ``initial_carry``'s shape: a ``ValueError`` naming what is expected."""
        spec, obs = self.spec, np.asarray(obs)
        want = ("B", spec["n_agents"], spec["obs_dim"])
        if obs.ndim != 3 or tuple(obs.shape[1:]) != want[1:]:
            raise ValueError(
                f"obs must be [B, {want[1]}, {want[2]}] (B envs, {want[1]} agents, "
                f"{want[2]} features each), got shape {list(obs.shape)}"
            )
        if not np.all(np.isfinite(obs)):
            raise ValueError("obs holds NaN or inf: the policy was trained on finite observations")
        carry_shape = [obs.shape[0]] + list(spec["carry_shape"])
        if list(np.shape(carry)) != carry_shape:
            raise ValueError(
                f"carry must be {carry_shape} (initial_carry({obs.shape[0]})), got shape "
                f"{list(np.shape(carry))}"
            )

    def __call__(self, carry, obs):
        self.check(carry, obs)
        w, x = self.w, np.asarray(obs, np.float32)
        if "Torso_0/LayerNorm_0/scale" in w:
            mean = x.mean(-1, keepdims=True)
            var = np.maximum(0.0, (x * x).mean(-1, keepdims=True) - mean * mean)
            x = (x - mean) / np.sqrt(var + 1e-6) * w["Torso_0/LayerNorm_0/scale"] + w[
                "Torso_0/LayerNorm_0/bias"
            ]
        for name in self.layers:
            x = self.act(x @ w[f"Torso_0/{name}/kernel"] + w[f"Torso_0/{name}/bias"])
        if self.gru:
            g = lambda k: w[f"ResetGRU_0/GRUCell_0/{k}"]  # noqa: E731
            h = np.asarray(carry, np.float32)
            r = sigmoid(x @ g("ir/kernel") + g("ir/bias") + h @ g("hr/kernel"))
            z = sigmoid(x @ g("iz/kernel") + g("iz/bias") + h @ g("hz/kernel"))
            n = np.tanh(x @ g("in/kernel") + g("in/bias") + r * (h @ g("hn/kernel") + g("hn/bias")))
            carry = x = (1.0 - z) * n + z * h
        out = x @ w["Dense_0/kernel"] + w["Dense_0/bias"]
        kind = self.spec["output"]
        if kind == "argmax":
            return carry, out.argmax(-1)
        if kind == "grid":
            return carry, np.asarray(self.spec["action_grid"], np.float32)[out.argmax(-1)]
        if kind == "tanh":
            return carry, np.tanh(out)
        return carry, np.clip(out, self.spec["low"], self.spec["high"])


if __name__ == "__main__":
    policy = Policy(Path(__file__).parent)
    spec = policy.spec
    _, actions = policy(
        policy.initial_carry(2), np.zeros((2, spec["n_agents"], spec["obs_dim"]), np.float32)
    )
    print("ok: actions", actions.shape)
