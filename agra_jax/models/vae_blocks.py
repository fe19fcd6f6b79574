"""Wan2.1 VAE building blocks in Flax Linen, channels-last ``[B, T, H, W, C]``, one full-sequence pass.

The reference (diffusers ``AutoencoderKLWan``, Wan's ``WanVAE_``) encodes in time chunks ``[1, 4, 4, ...]``
and decodes one latent frame at a time with a two-frame feature cache. That equals one pass over the
whole clip in which every causal conv zero-pads ``k_t - 1`` frames in front, plus two rules:

* ``downsample3d``: ``out = concat(x_s[:, :1], time_conv_valid_stride2(x_s))`` where ``x_s`` is the
  spatially downsampled sequence (``1 + 2k`` -> ``1 + k``; ``1 + 4k`` -> ``1 + 2k``).
* ``upsample3d``: frame 0 bypasses ``time_conv``; frames ``1..`` go through the causal ``time_conv``
  with a fresh zero history (frame 0 is not in their context); its two channel halves are interleaved
  in time (``T`` -> ``1 + 2(T - 1)``); the spatial upsample then applies to every frame.

Parameter names mirror diffusers (``down_blocks_{i}``, ``mid_block/resnets_0``, ``up_blocks_{i}/upsamplers_0``)
so the key maps in ``agra_jax.convert.wan_vae`` are one-to-one. Norm statistics run in fp32.
"""

from __future__ import annotations

import math
from typing import Any

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from agra_jax.models.layers import attention

F32 = jnp.float32
Dtype = Any


class Conv3d(nn.Module):
    """3-D convolution computed with 2-D convolutions over the ``k_t`` temporal taps.

    Same parameters as ``nn.Conv`` (``kernel [kT, kH, kW, I, O]``, ``bias [O]``) and the same result
    up to float summation order. XLA's CPU backend runs 2-D convolutions several times faster than
    3-D ones (measured 4x on the tiny VAE's shapes) and is slowest on few channels, so the formulation
    follows the widths (one code path per shape class, chosen at trace time; see ``bench vae``):

    * ``I < 16``: the ``k_t`` taps are folded into the input channels (one conv over ``k_t * I``);
      otherwise one 2-D conv per tap, summed.
    * ``O < 8`` and at most 48 (folded) input channels (3x3, unit stride): space-to-depth by 2 along W
      (``[H, W, I] -> [H, W/2, 2I]``, block kernel ``[3, 3, 2I, 2O]``, twice the multiply-adds): 4x faster
      on the micro VAE's 4-channel full-resolution convs.

    The real VAE (``base_dim`` 96) only folds its RGB ``conv_in``; its RGB ``conv_out`` reads 96 channels
    and keeps the plain per-tap path.
    ``padding``: ``((t0, t1), (h0, h1), (w0, w1))`` zeros, applied before the (strided) convolution.
    """

    features: int
    kernel_size: tuple[int, int, int]
    strides: tuple[int, int, int] = (1, 1, 1)
    padding: tuple[tuple[int, int], ...] = ((0, 0), (0, 0), (0, 0))
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kt, kh, kw = self.kernel_size
        st, sh, sw = self.strides
        kernel = self.param(
            "kernel", nn.initializers.lecun_normal(), (kt, kh, kw, x.shape[-1], self.features), self.param_dtype
        )
        bias = self.param("bias", nn.initializers.zeros, (self.features,), self.param_dtype)
        x = x.astype(self.dtype)
        (t0, t1), hw_pad = self.padding[0], tuple(self.padding[1:])
        x = jnp.pad(x, ((0, 0), (t0, t1), (0, 0), (0, 0), (0, 0)))
        b, t, h, w, c = x.shape
        t_out = (t - kt) // st + 1
        taps = [jax.lax.slice_in_dim(x, k, k + st * (t_out - 1) + 1, stride=st, axis=1) for k in range(kt)]
        kernel = kernel.astype(self.dtype)
        if kt > 1 and c < 16:  # fold the taps into the channels: [kh, kw, kt * I, O]
            taps, kernels = [jnp.concatenate(taps, axis=-1)], [jnp.moveaxis(kernel, 0, 2).reshape(kh, kw, kt * c, -1)]
        else:
            kernels = list(kernel)
        out = None
        for frames, k in zip(taps, kernels, strict=True):
            y = _conv2d(frames.reshape(b * t_out, h, w, frames.shape[-1]), k, (sh, sw), hw_pad)
            out = y if out is None else out + y
        out = out + bias.astype(self.dtype)
        return out.reshape(b, t_out, *out.shape[1:])


# ``_W_BLOCKS[j, blk, pos, wo]``: tap ``j`` of a width-3 kernel reads input column ``pos`` of W-block
# ``blk - 1`` (relative to the output's block) for output column ``wo`` of a block of 2.
_W_BLOCKS = np.zeros((3, 3, 2, 2), np.float32)
for _wo in range(2):
    for _j in range(3):
        _blk, _pos = divmod(_wo + _j - 1, 2)
        _W_BLOCKS[_j, _blk + 1, _pos, _wo] = 1.0


def _conv2d(x: jax.Array, kernel: jax.Array, strides: tuple[int, int], padding) -> jax.Array:
    """NHWC 2-D convolution, ``kernel [kh, kw, I, O]``; space-to-depth along W when ``O < 8`` and ``I <= 48``
    (see ``Conv3d``)."""
    n, h, w, c = x.shape
    kh, kw, _, o = kernel.shape
    if o < 8 and c <= 48 and kw == 3 and strides == (1, 1) and tuple(padding[1]) == (1, 1) and w % 2 == 0:
        blocks = jnp.einsum("jbpw,hjco->hbpcwo", jnp.asarray(_W_BLOCKS, kernel.dtype), kernel)
        y = jax.lax.conv_general_dilated(
            x.reshape(n, h, w // 2, 2 * c),
            blocks.reshape(kh, 3, 2 * c, 2 * o),
            (1, 1),
            (tuple(padding[0]), (1, 1)),
            dimension_numbers=("NHWC", "HWIO", "NHWC"),
        )
        return y.reshape(n, y.shape[1], w, o)
    return jax.lax.conv_general_dilated(x, kernel, strides, padding, dimension_numbers=("NHWC", "HWIO", "NHWC"))


def causal_conv3d(
    features: int,
    kernel: tuple[int, int, int],
    *,
    dtype: Dtype,
    param_dtype: Dtype,
    stride: tuple[int, int, int] = (1, 1, 1),
    causal: bool = True,
    name: str | None = None,
) -> Conv3d:
    """``WanCausalConv3d``: zero-pad ``k_t - 1`` frames in front (none after) and ``k // 2`` on H and W.

    ``causal=False`` is the unpadded conv of ``downsample3d``'s ``time_conv``.
    """
    kt, kh, kw = kernel
    padding = ((kt - 1, 0), (kh // 2, kh // 2), (kw // 2, kw // 2)) if causal else ((0, 0), (0, 0), (0, 0))
    return Conv3d(features, kernel, stride, padding, dtype=dtype, param_dtype=param_dtype, name=name)


class ChannelRMSNorm(nn.Module):
    """``WanRMS_norm``: ``x / max(||x||_2 over C, 1e-12) * sqrt(C) * gamma`` (``F.normalize``, no eps in a mean).

    The normalisation runs in fp32 and is cast to ``dtype`` before the scale, as in diffusers.
    """

    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        channels = x.shape[-1]
        gamma = self.param("gamma", nn.initializers.ones, (channels,), self.param_dtype)
        x32 = x.astype(F32)
        norm = jnp.sqrt(jnp.sum(x32 * x32, axis=-1, keepdims=True))
        y = (x32 / jnp.maximum(norm, 1e-12)).astype(self.dtype)
        return y * math.sqrt(channels) * gamma.astype(self.dtype)


class ResidualBlock(nn.Module):
    """``shortcut(x) + conv2(SiLU(norm2(conv1(SiLU(norm1(x))))))``; 1x1x1 shortcut when widths differ.

    Dropout is 0 in Wan2.1 (and the VAE is frozen), so there is none.
    """

    out_dim: int
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        shortcut = x
        if x.shape[-1] != self.out_dim:
            shortcut = causal_conv3d(self.out_dim, (1, 1, 1), name="conv_shortcut", **kw)(x)
        y = nn.silu(ChannelRMSNorm(name="norm1", **kw)(x))
        y = causal_conv3d(self.out_dim, (3, 3, 3), name="conv1", **kw)(y)
        y = nn.silu(ChannelRMSNorm(name="norm2", **kw)(y))
        y = causal_conv3d(self.out_dim, (3, 3, 3), name="conv2", **kw)(y)
        return y + shortcut


class AttentionBlock(nn.Module):
    """Per-frame single-head self-attention over ``H*W`` (scale ``1/sqrt(C)``) with a residual."""

    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        b, t, h, w, c = x.shape
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        y = ChannelRMSNorm(name="norm", **kw)(x)
        qkv = nn.Conv(3 * c, (1, 1), name="to_qkv", **kw)(y)  # 2-D conv; (B, T) are batch dims
        q, k, v = jnp.split(qkv.reshape(b * t, h * w, 1, 3 * c), 3, axis=-1)
        out = attention(q, k, v, implementation="xla").reshape(b, t, h, w, c)
        return x + nn.Conv(c, (1, 1), name="proj", **kw)(out)


class Resample(nn.Module):
    """``WanResample`` as a full-sequence op (see the module docstring for the two temporal rules).

    ``mode``: ``downsample2d`` | ``downsample3d`` (ZeroPad2d right/bottom + 3x3 stride-2 conv) or
    ``upsample2d`` | ``upsample3d`` (nearest x2 + 3x3 conv to ``out_dim``).
    """

    mode: str
    out_dim: int
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        c = x.shape[-1]
        if self.mode == "upsample3d" and x.shape[1] > 1:
            rest = causal_conv3d(2 * c, (3, 1, 1), name="time_conv", **kw)(x[:, 1:])  # fresh zero history
            b, t, h, w, _ = rest.shape
            rest = rest.reshape(b, t, h, w, 2, c).transpose(0, 1, 4, 2, 3, 5).reshape(b, 2 * t, h, w, c)
            x = jnp.concatenate([x[:, :1], rest], axis=1)
        if self.mode in ("upsample2d", "upsample3d"):
            x = jnp.repeat(jnp.repeat(x, 2, axis=2), 2, axis=3)  # nearest-exact x2
            return nn.Conv(self.out_dim, (3, 3), padding=((1, 1), (1, 1)), name="resample", **kw)(x)
        if self.mode not in ("downsample2d", "downsample3d"):
            raise ValueError(f"Resample.mode {self.mode!r}: use downsample2d/3d or upsample2d/3d")
        x = nn.Conv(c, (3, 3), strides=(2, 2), padding=((0, 1), (0, 1)), name="resample", **kw)(x)
        if self.mode == "downsample3d" and x.shape[1] > 1:
            conv = causal_conv3d(c, (3, 1, 1), stride=(2, 1, 1), causal=False, name="time_conv", **kw)
            x = jnp.concatenate([x[:, :1], conv(x)], axis=1)
        return x


class MidBlock(nn.Module):
    """``resnets_0 -> attentions_0 -> resnets_1`` at constant width."""

    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        c = x.shape[-1]
        x = ResidualBlock(c, name="resnets_0", **kw)(x)
        x = AttentionBlock(name="attentions_0", **kw)(x)
        return ResidualBlock(c, name="resnets_1", **kw)(x)


def encoder_stages(base_dim: int, dim_mult: tuple[int, ...]) -> list[int]:
    """Output width of each encoder stage (``base_dim * dim_mult``)."""
    return [base_dim * m for m in dim_mult]


class Encoder(nn.Module):
    """``WanEncoder3d``: video ``[B, T, H, W, 3]`` -> ``[B, 1 + (T-1)/4, H/8, W/8, 2 z_dim]``.

    ``down_blocks`` is the flat diffusers list: per stage ``num_res_blocks`` residual blocks, then a
    down-sampler for every stage but the last (``downsample3d`` where ``temporal_downsample[i]``).
    """

    base_dim: int
    z_dim: int
    dim_mult: tuple[int, ...]
    num_res_blocks: int
    temporal_downsample: tuple[bool, ...]
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        x = causal_conv3d(self.base_dim, (3, 3, 3), name="conv_in", **kw)(x)
        index = 0
        stages = encoder_stages(self.base_dim, self.dim_mult)
        for i, out_dim in enumerate(stages):
            for _ in range(self.num_res_blocks):
                x = ResidualBlock(out_dim, name=f"down_blocks_{index}", **kw)(x)
                index += 1
            if i != len(stages) - 1:
                mode = "downsample3d" if self.temporal_downsample[i] else "downsample2d"
                x = Resample(mode, out_dim, name=f"down_blocks_{index}", **kw)(x)
                index += 1
        x = MidBlock(name="mid_block", **kw)(x)
        x = nn.silu(ChannelRMSNorm(name="norm_out", **kw)(x))
        return causal_conv3d(2 * self.z_dim, (3, 3, 3), name="conv_out", **kw)(x)


class UpBlock(nn.Module):
    """``num_res_blocks + 1`` residual blocks then an optional up-sampler to ``out_dim // 2`` channels."""

    out_dim: int
    num_resnets: int
    upsample_mode: str | None
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        for r in range(self.num_resnets):
            x = ResidualBlock(self.out_dim, name=f"resnets_{r}", **kw)(x)
        if self.upsample_mode is not None:
            x = Resample(self.upsample_mode, self.out_dim // 2, name="upsamplers_0", **kw)(x)
        return x


class Decoder(nn.Module):
    """``WanDecoder3d``: latents ``[B, T, h, w, z_dim]`` -> video ``[B, 1 + 4(T-1), 8h, 8w, 3]`` (unclamped).

    Stage widths are ``base_dim * dim_mult`` reversed; every up-sampler halves the width, so a stage
    after the first starts from half the previous stage's width (Wan2.1's ``in_dim // 2``).
    """

    base_dim: int
    dim_mult: tuple[int, ...]
    num_res_blocks: int
    temporal_upsample: tuple[bool, ...]
    out_channels: int = 3
    dtype: Dtype = F32
    param_dtype: Dtype = F32

    @nn.compact
    def __call__(self, z: jax.Array) -> jax.Array:
        kw = dict(dtype=self.dtype, param_dtype=self.param_dtype)
        stages = [self.base_dim * m for m in self.dim_mult[::-1]]
        x = causal_conv3d(stages[0], (3, 3, 3), name="conv_in", **kw)(z)
        x = MidBlock(name="mid_block", **kw)(x)
        for i, out_dim in enumerate(stages):
            mode = None
            if i != len(stages) - 1:
                mode = "upsample3d" if self.temporal_upsample[i] else "upsample2d"
            x = UpBlock(out_dim, self.num_res_blocks + 1, mode, name=f"up_blocks_{i}", **kw)(x)
        x = nn.silu(ChannelRMSNorm(name="norm_out", **kw)(x))
        return causal_conv3d(self.out_channels, (3, 3, 3), name="conv_out", **kw)(x)
