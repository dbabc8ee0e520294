"""Pre-norm transformer blocks (reference `vit_dev.py TransformerEnc`), with optional CLN and pose cross-attention.

Block: `x = x + Attn(Norm(x))`, `x = x + FF(Norm(x))`; a final Norm after the last block. Norm is one of
  - non-affine LayerNorm (the backbones; the reference's ConditionalLN with rescale=False),
  - CLN: the same, scaled/shifted by a per-sample scalar pair (layers 2i, 2i+1 in block i, 2*depth the final),
  - affine LayerNorm (the fusion encoder, `nn.LayerNorm(256)` in the reference).
"""
from __future__ import annotations

from typing import Optional

import flax.linen as nn
import jax
import jax.numpy as jnp

from flexloc_jax.nn.conditional import cond_norm
from flexloc_jax.nn.layers import LN_EPS, Dropout, Linear, gelu, layer_norm, wide_dtype

NEG_INF = -1e30  # Finite, so an all-masked row gives a uniform softmax instead of NaN.


class Attention(nn.Module):
  """Multi-head attention: qkv Linear(D -> 3*H*dh, no bias), softmax(q k^T / sqrt(dh)), dropout on the
  probabilities, output Linear(H*dh -> D) and dropout. `context` (B, Tc, D) switches to cross-attention;
  its weights (B, H, T, Tc) are then sown as intermediates `attention_weights` (apply with
  mutable=["intermediates"] to read them; with model.skip_dropped False, as a lax.cond branch cannot sow).
  The softmax runs in float32 at least (`wide_dtype`), the matmuls in the activations' dtype."""
  heads: int
  dim_head: int
  dropout: float = 0.0

  @nn.compact
  def __call__(self, x, *, train: bool, key_mask: Optional[jax.Array] = None, context=None):
    b, t, d = x.shape
    inner = self.heads * self.dim_head
    if context is None:
      qkv = Linear(3 * inner, use_bias=False, name="qkv")(x)          # (B, T, 3*H*dh)
      q, k, v = jnp.split(qkv, 3, axis=-1)
    else:
      q = Linear(inner, use_bias=False, name="q")(x)
      k, v = jnp.split(Linear(2 * inner, use_bias=False, name="kv")(context), 2, axis=-1)
    split = lambda a: a.reshape(a.shape[0], a.shape[1], self.heads, self.dim_head)
    q, k, v = split(q), split(k), split(v)                               # (B, T, H, dh)
    logits = jnp.einsum("bqhd,bkhd->bhqk", q, k) * (self.dim_head ** -0.5)
    logits = logits.astype(wide_dtype(logits.dtype))                   # softmax in float32 at least
    if key_mask is not None:                                             # key_mask (B, Tk): True = attend
      logits = jnp.where(key_mask[:, None, None, :], logits, NEG_INF)
    probs = jax.nn.softmax(logits, axis=-1).astype(v.dtype)
    if context is not None:
      self.sow("intermediates", "attention_weights", probs)
    probs = Dropout(self.dropout)(probs, deterministic=not train)
    out = jnp.einsum("bhqk,bkhd->bqhd", probs, v).reshape(b, t, inner)
    out = Linear(d, name="out")(out)
    return Dropout(self.dropout)(out, deterministic=not train)


class FeedForward(nn.Module):
  """Linear(D -> mlp), exact GELU, dropout, Linear(mlp -> D), dropout."""
  mlp_dim: int
  dropout: float = 0.0

  @nn.compact
  def __call__(self, x, *, train: bool):
    h = Dropout(self.dropout)(gelu(Linear(self.mlp_dim, name="fc1")(x)), deterministic=not train)
    return Dropout(self.dropout)(Linear(x.shape[-1], name="fc2")(h), deterministic=not train)


class TransformerEncoder(nn.Module):
  """`depth` pre-norm blocks and a final norm over tokens (B, T, D).

  Args at call: `key_mask` (B, T) masks keys (padding/dropped tokens); `cln` (B, 2*depth+1, 2) switches
  every norm to CLN; `pose_context` (B, Tc, D) adds a cross-attention sublayer per block whose keys and
  values are the pose embedding (the `cross_attention` conditioning baseline).
  """
  depth: int
  heads: int
  dim_head: int
  mlp_dim: int
  dropout: float = 0.0
  affine_norm: bool = False

  @staticmethod
  def num_cln_layers(depth: int) -> int:
    return 2 * depth + 1

  def _norm(self, x, layer: int, cln, name: str):
    if cln is not None:
      return cond_norm(x, cln[:, layer], num_axes=1)
    if self.affine_norm:
      return nn.LayerNorm(epsilon=LN_EPS, dtype=x.dtype, name=name)(x)  # statistics in float32, out in x's
    return layer_norm(x)

  @nn.compact
  def __call__(self, x, *, train: bool, key_mask=None, cln=None, pose_context=None):
    if cln is not None and cln.shape[1] != self.num_cln_layers(self.depth):
      raise ValueError(f"TransformerEncoder: cln must have {self.num_cln_layers(self.depth)} layers, "
                       f"got {cln.shape}")
    for i in range(self.depth):
      h = self._norm(x, 2 * i, cln, f"norm_attn_{i}")
      x = x + Attention(self.heads, self.dim_head, self.dropout, name=f"attn_{i}")(
          h, train=train, key_mask=key_mask)
      if pose_context is not None:
        x = x + Attention(self.heads, self.dim_head, self.dropout, name=f"cond_xattn_{i}")(
            layer_norm(x), train=train, context=pose_context)
      h = self._norm(x, 2 * i + 1, cln, f"norm_ff_{i}")
      x = x + FeedForward(self.mlp_dim, self.dropout, name=f"ff_{i}")(h, train=train)
    return self._norm(x, 2 * self.depth, cln, "norm_final")
