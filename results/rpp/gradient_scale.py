"""The per-weight gradient scale of an MPN's MAPPO loss on wildlife (egocentric, drift 0 and 6),
the scale ``alg.rpp_penalty``'s default is reasoned from (docs/design.md §18): one seed at the
default settings with ``pse=none``; at some updates, the logged ``grad_norm`` (the global norm of
a minibatch's gradient, before clipping) over the square root of the parameter count is the root
mean square gradient per weight, printed beside the root mean square of the kernels.

    python results/rpp/gradient_scale.py > results/rpp/gradient_scale.txt
"""

import jax
import numpy as np

from pse_jax.experiment import build, compose

for noise in (0, 6):
    overrides = ["env=wildlife", "env.obs=egocentric", "alg.network=mpn", "pse=none"]
    exp = build(compose([*overrides, f"env.noise={noise}", "seeds=1"]))
    learner = exp.learner()
    state = jax.jit(learner.init)(jax.random.PRNGKey(0))
    update = jax.jit(learner.update)
    leaves = jax.tree_util.tree_leaves_with_path(state.train.params)
    count = sum(x.size for _, x in leaves)
    for u in range(1, 61):
        state, metrics = update(state)
        if u in (1, 5, 20, 60):
            grads = np.asarray(metrics["grad_norm"]).ravel()
            kernels = [
                np.asarray(x).ravel()
                for p, x in jax.tree_util.tree_leaves_with_path(state.train.params)
                if "kernel" in jax.tree_util.keystr(p)
            ]
            weight_rms = float(np.sqrt(np.mean(np.square(np.concatenate(kernels)))))
            print(
                f"drift {noise} update {u}: gradient rms per weight "
                f"{float(grads.mean()) / np.sqrt(count):.2e} (grad_norm {float(grads.mean()):.3g}, "
                f"{count} parameters), kernel rms {weight_rms:.3f}",
                flush=True,
            )
