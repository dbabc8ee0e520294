"""The study modules (flexloc_jax/lab) import side by side in one process: each defines its absl flags only
when run as a program, so that two of them naming the same flag (`size`, `steps`) do not collide."""
import subprocess
import sys

CODE = r"""
import importlib, pkgutil
import flexloc_jax.lab as lab
names = sorted(m.name for m in pkgutil.walk_packages(lab.__path__, "flexloc_jax.lab."))
done = []
for name in names:
  try:
    importlib.import_module(name)
  except ModuleNotFoundError as e:
    if e.name != "torch":  # the torch ports need torch, which CI does not install
      raise
    continue
  done.append(name)
print(len(names), " ".join(done))
"""


def test_every_study_module_imports_beside_every_other():
  res = subprocess.run([sys.executable, "-c", CODE], capture_output=True, text=True, timeout=300)
  assert res.returncode == 0, res.stderr[-2000:]
  count, *done = res.stdout.split()
  assert int(count) >= 10 and {"flexloc_jax.lab.optimizer_probe", "flexloc_jax.lab.backbone_probe",
                               "flexloc_jax.lab.compile_probe", "flexloc_jax.lab.batchnorm_speed"} <= set(done)
