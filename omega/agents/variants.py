"""The three ablation variants of the paper as data, so one compiled program serves all.

A variant is a float32 array ``[use_latent, use_estimate]``:

* ``use_latent`` gates the β-VAE path: the latent μ_t enters the actor input multiplied by it,
  and the reconstruction and KL losses are multiplied by it. At 0 the μ/log-variance heads
  and the decoder get exactly zero gradient.
* ``use_estimate`` gates the explicit estimation: v̂_t enters the actor input multiplied by
  it, and the velocity-MSE and contact-BCE losses are multiplied by it. At 0 the velocity
  and contact heads get exactly zero gradient.

The shared encoder trunk is trained by whichever losses are enabled.
"""

from __future__ import annotations

from typing import Dict

import jax.numpy as jnp
import numpy as np

LATENT = 0
ESTIMATE = 1

VARIANTS: Dict[str, np.ndarray] = {
    "proposed": np.array([1.0, 1.0], np.float32),
    "estimation_only": np.array([0.0, 1.0], np.float32),
    "latent_only": np.array([1.0, 0.0], np.float32),
}


def variant_array(name_or_array) -> jnp.ndarray:
    """Return the (2,) float32 mask for a variant name or pass an array through."""
    if isinstance(name_or_array, str):
        if name_or_array not in VARIANTS:
            raise KeyError(f"unknown variant {name_or_array!r}; known: {sorted(VARIANTS)}")
        return jnp.asarray(VARIANTS[name_or_array])
    return jnp.asarray(name_or_array, jnp.float32)
