"""The VAE of Ma's report: an image encoder (Table 2), an image decoder (Table 3) and an action
decoder (Table 4) on a shared latent z.

Table 3's first Dense layer is written "128x128x64" in the report, which cannot be right for its
three stride-2 transposed convolutions after a 2x upsampling (a 16x enlargement); here the Dense
layer produces a ceil(H/16) x ceil(W/16) x 64 map so that the decoder ends at the input size
(cropped when H or W is not a multiple of 16).
"""

from __future__ import annotations

import dataclasses
import math
from typing import Literal

import flax.linen as nn
import jax
import jax.numpy as jnp

from mvt_jax.config import require
from mvt_jax.models.cnn import ConvConfig, ConvTrunk


@dataclasses.dataclass(frozen=True)
class VAEConfig:
    conv: ConvConfig = dataclasses.field(default_factory=ConvConfig)
    encoder_hidden: tuple[int, ...] = (64, 32)  # Table 2's dense layers
    latent_dim: int = 10
    decoder_channels: int = 64  # channels of the Dense layer's map
    deconv_features: tuple[int, ...] = (64, 32)  # then a last transposed conv to 3 channels
    # The report's last layer is a ReLU, and it is the default: with a sigmoid (Adam 1e-3) the
    # mostly white images' logits ended at 29 +- 10, the image MSE never moved from its first
    # epoch, the decoder never read z and the KL alone collapsed the encoder (RESULTS.md,
    # 2026-12-15). A sigmoid keeps reconstructions inside [0, 1].
    image_activation: Literal["relu", "sigmoid"] = "relu"
    # How each x2 step of the decoder upsamples: the report's stride-2 transposed convolution, or
    # a 3x3 convolution to 4x the channels rearranged into a 2x2 block of pixels (sub-pixel):
    # same output shapes and receptive field, ordinary convolutions (see RESULTS.md for speed).
    upsampling: Literal["transpose", "subpixel"] = "transpose"
    # Initial bias of the log-variance layer. 0 (Keras' default, the report's) starts z with unit
    # noise, which drowns the action head's signal while the mean is still uninformative; a
    # negative value starts nearly deterministic (the KL term then decides how much noise stays).
    log_var_bias_init: float = 0.0
    # What the action decoder (Table 4: Dense 1 on z) outputs: "angle", the report's one number,
    # or "vector", two numbers read as (cos, sin) of the action: a linear map of z then reaches
    # every direction without a seam at +-pi, and the error of a sample says which way to move
    # in both components (group_study trains it on the distance to the target's unit vector).
    action_head: Literal["angle", "vector"] = "angle"

    def validate(self) -> None:
        self.conv.validate()
        require(self.latent_dim >= 1, f"model.latent_dim must be >= 1, got {self.latent_dim}")
        require(self.decoder_channels >= 1, "model.decoder_channels must be >= 1")
        require(
            self.image_activation in ("relu", "sigmoid"), "model.image_activation: relu|sigmoid"
        )
        require(
            self.upsampling in ("transpose", "subpixel"), "model.upsampling: transpose|subpixel"
        )
        require(self.action_head in ("angle", "vector"), "model.action_head: angle|vector")


class Encoder(nn.Module):
    """[B, H, W, 3] -> (mean [B, Z], log-variance [B, Z]) of q(z | x)."""

    config: VAEConfig

    @nn.compact
    def __call__(self, images: jax.Array, train: bool) -> tuple[jax.Array, jax.Array]:
        x = ConvTrunk(self.config.conv, name="trunk")(images, train)
        for i, width in enumerate(self.config.encoder_hidden):
            x = nn.relu(nn.Dense(width, name=f"hidden{i}")(x))
        z = self.config.latent_dim
        bias = nn.initializers.constant(self.config.log_var_bias_init)
        return nn.Dense(z, name="mean")(x), nn.Dense(z, bias_init=bias, name="log_var")(x)


class ImageDecoder(nn.Module):
    """z [B, Z] -> image [B, H, W, 3]."""

    config: VAEConfig
    image_shape: tuple[int, int]

    @nn.compact
    def __call__(self, z: jax.Array, train: bool) -> jax.Array:
        cfg = self.config
        scale = 2 ** (1 + len(cfg.deconv_features) + 1)  # upsampling, deconvs, last deconv
        h0, w0 = (math.ceil(s / scale) for s in self.image_shape)
        x = nn.relu(nn.Dense(h0 * w0 * cfg.decoder_channels, name="dense")(z))
        x = x.reshape(z.shape[0], h0, w0, cfg.decoder_channels)
        x = nn.Dropout(cfg.conv.dropout, deterministic=not train)(x)
        x = jnp.repeat(jnp.repeat(x, 2, axis=1), 2, axis=2)  # UpSampling2D, nearest
        for i, features in enumerate(cfg.deconv_features):
            x = nn.relu(self._upsample(x, features, f"deconv{i}"))
        x = self._upsample(x, 3, "deconv_out")[:, : self.image_shape[0], : self.image_shape[1]]
        return nn.sigmoid(x) if cfg.image_activation == "sigmoid" else nn.relu(x)

    def _upsample(self, x: jax.Array, features: int, name: str) -> jax.Array:
        """[B, h, w, C] -> [B, 2h, 2w, features]."""
        if self.config.upsampling == "transpose":
            return nn.ConvTranspose(features, (3, 3), strides=(2, 2), padding="SAME", name=name)(x)
        return depth_to_space(nn.Conv(4 * features, (3, 3), padding="SAME", name=name)(x))


def depth_to_space(x: jax.Array) -> jax.Array:
    """[B, h, w, 4F] -> [B, 2h, 2w, F]: channel block k of pixel (i, j) goes to pixel
    (2i + k // 2, 2j + k % 2)."""
    b, h, w, c = x.shape
    f = c // 4
    x = x.reshape(b, h, w, 2, 2, f).transpose(0, 1, 3, 2, 4, 5)
    return x.reshape(b, 2 * h, 2 * w, f)


class VAE(nn.Module):
    """Encoder, image decoder and action decoder (Table 4: Dense 1 on z)."""

    config: VAEConfig
    image_shape: tuple[int, int]

    def setup(self):
        self.encoder = Encoder(self.config)
        self.image_decoder = ImageDecoder(self.config, self.image_shape)
        self.action_decoder = nn.Dense(2 if self.config.action_head == "vector" else 1)

    def __call__(
        self, images: jax.Array, rng: jax.Array, train: bool = False, sample: bool = True
    ) -> dict:
        """Samples z by reparameterisation (sample=False: z is the mean, as a policy reads it);
        returns mean, log_var, z, image, action [B] and action_head [B, 1 or 2] (the decoder's
        raw output, see VAEConfig.action_head)."""
        mean, log_var = self.encoder(images, train)
        z = mean
        if sample:
            z = mean + jnp.exp(0.5 * log_var) * jax.random.normal(rng, mean.shape)
        head, action = self.decode_action(z)
        return {
            "mean": mean,
            "log_var": log_var,
            "z": z,
            "image": self.image_decoder(z, train),
            "action": action,
            "action_head": head,
        }

    def decode_action(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(raw head output [B, 1 or 2], action [B]) from z [B, Z]."""
        head = self.action_decoder(z)
        if self.config.action_head == "vector":
            return head, jnp.arctan2(head[:, 1], head[:, 0])
        return head, head[:, 0]

    def encode(self, images: jax.Array) -> jax.Array:
        """Mean of q(z | x) [B, Z] (what a policy reads: deterministic)."""
        return self.encoder(images, False)[0]

    def decode(self, z: jax.Array) -> tuple[jax.Array, jax.Array]:
        """(image [B, H, W, 3], action [B]) decoded from z [B, Z]."""
        return self.image_decoder(z, False), self.decode_action(z)[1]

    def act(self, images: jax.Array) -> jax.Array:
        """Action [B] from the mean latent."""
        return self.decode_action(self.encode(images))[1]
