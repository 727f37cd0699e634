"""The CNN baseline of Ma's report (Table 1): image -> action, no latent space.

The convolutional trunk (two 3x3 stride-2 convolutions, 2x2 max-pool, dropout) is shared with the
VAE encoder (Table 2 uses "the same convs"). Padding is VALID, Keras' default.
"""

from __future__ import annotations

import dataclasses

import flax.linen as nn
import jax

from mvt_jax.config import require


@dataclasses.dataclass(frozen=True)
class ConvConfig:
    """Widths of the shared trunk; the report's values are the defaults."""

    conv_features: tuple[int, ...] = (32, 64)
    dropout: float = 0.25

    def validate(self) -> None:
        require(len(self.conv_features) >= 1, "model.conv_features must not be empty")
        require(all(f >= 1 for f in self.conv_features), "model.conv_features must be >= 1")
        require(0.0 <= self.dropout < 1.0, f"model.dropout must be in [0, 1), got {self.dropout}")


class ConvTrunk(nn.Module):
    """[B, H, W, C] images in [0, 1] -> [B, F] flattened features."""

    config: ConvConfig

    @nn.compact
    def __call__(self, images: jax.Array, train: bool) -> jax.Array:
        x = images
        for i, features in enumerate(self.config.conv_features):
            x = nn.relu(
                nn.Conv(features, (3, 3), strides=(2, 2), padding="VALID", name=f"conv{i}")(x)
            )
        x = nn.max_pool(x, (2, 2), strides=(2, 2))
        x = nn.Dropout(self.config.dropout, deterministic=not train)(x)
        return x.reshape(x.shape[0], -1)


class CNNPolicy(nn.Module):
    """Table 1: trunk -> Dense 128 relu -> Dense 1 (the action, rad per step) -> [B]."""

    config: ConvConfig
    hidden: int = 128

    @nn.compact
    def __call__(self, images: jax.Array, train: bool = False) -> jax.Array:
        x = ConvTrunk(self.config, name="trunk")(images, train)
        x = nn.relu(nn.Dense(self.hidden, name="hidden")(x))
        return nn.Dense(1, name="action")(x)[:, 0]
