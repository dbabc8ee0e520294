"""Backend-aware defaults: `auto` conv impls resolve to the CPU's matmul forms on the CPU and to XLA's own
convolution elsewhere; the skip rule follows the resolved impl; the malloc tuning stays off for accelerators."""
from __future__ import annotations

import jax
import pytest

from flexloc_jax import config as config_lib
from flexloc_jax import models
from flexloc_jax.models import spec as spec_lib
from flexloc_jax.runtime import malloc


@pytest.mark.parametrize("backend,cnn,resnet", [("cpu", "patches", "winograd"), ("gpu", "xla", "xla"),
                                                ("tpu", "xla", "xla")])
def test_auto_conv_impls_resolve_by_backend(monkeypatch, backend, cnn, resnet):
  monkeypatch.setattr(jax, "default_backend", lambda: backend)
  for variant, size, backbone in (("condconv", "cpu", "cnn"), ("cln", "tiny", "resnet18")):
    cfg = config_lib.get_config(variant, size)
    assert (cfg.model.cnn_conv, cfg.model.resnet_conv) == ("auto", "auto")
    cfg.model.image_backbone = backbone
    spec = models.ModelSpec.from_config(cfg)
    assert (spec.cnn_conv, spec.resnet_conv) == (cnn, resnet)
    # Convolutional encoders are skipped under lax.cond only with the matmul forms (no XLA conv backward).
    assert spec.skip_dropped_convs == (backend == "cpu")
    assert spec.skips("camera") == (backend == "cpu") and spec.skips("audio")


def test_explicit_conv_impl_is_kept_on_every_backend(monkeypatch):
  for backend in ("cpu", "gpu"):
    monkeypatch.setattr(jax, "default_backend", lambda backend=backend: backend)
    cfg = config_lib.get_config("condconv", "cpu")
    cfg.model.cnn_conv = "xla"
    spec = models.ModelSpec.from_config(cfg)
    assert spec.cnn_conv == "xla" and not spec.skip_dropped_convs  # an override changes the derived skip too
    assert spec_lib.resolve_convs("patches", "winograd", backend) == ("patches", "winograd")


@pytest.mark.parametrize("platforms,expected", [("cpu", False), ("cuda", True), ("tpu", True), ("cuda,cpu", True),
                                                ("cpu,cuda", False)])
def test_malloc_tuning_only_when_jax_runs_on_the_cpu(monkeypatch, platforms, expected):
  monkeypatch.setenv("JAX_PLATFORMS", platforms)
  assert malloc.accelerator_expected() is expected


def test_malloc_tuning_sees_an_installed_gpu_plugin(monkeypatch):
  monkeypatch.delenv("JAX_PLATFORMS", raising=False)

  class Dist:
    def __init__(self, name):
      self.metadata = {"Name": name}

  monkeypatch.setattr(malloc.importlib.metadata, "distributions", lambda: [Dist("numpy"), Dist("jax_cuda12_plugin")])
  assert malloc.accelerator_expected()
  monkeypatch.setattr(malloc.importlib.metadata, "distributions", lambda: [Dist("numpy"), Dist("jaxlib")])
  assert not malloc.accelerator_expected()
