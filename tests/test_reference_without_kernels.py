"""The seam is real: msjax trains and predicts with `impl="reference"` while
msjax.kernels cannot be imported, and `impl="auto"` then falls back to the
reference instead of failing.

One subprocess (a fresh interpreter, so no earlier import of msjax.kernels
can hide a dependency) with an import hook that refuses `msjax.kernels` and
everything under it; it runs train.py's main for 2 steps on a tiny config,
then the Predictor on the checkpoint, and prints what it saw.
"""

import json
import os
import subprocess
import sys
import textwrap

import pytest

from training_run import REPO, TRAIN, environment, write_tiny_config

SCRIPT = textwrap.dedent("""
    import importlib.abc, json, runpy, sys

    class RefuseKernels(importlib.abc.MetaPathFinder):
      def find_spec(self, name, path=None, target=None):
        if name == "msjax.kernels" or name.startswith("msjax.kernels."):
          raise ImportError(f"{name} refused by the test")
        return None

    sys.meta_path.insert(0, RefuseKernels())
    config_path, workdir, train_py, impl = sys.argv[1:5]

    from msjax import models
    resolved = models.resolve_impl(models.tiny_config(impl=impl))
    try:
      models.build_model(models.tiny_config(impl="cpu"))
      cpu_error = None
    except ValueError as error:
      cpu_error = str(error)

    sys.argv = [train_py, f"--config={config_path}", f"--workdir={workdir}",
                "--config.total_steps=2", f"--config.model.impl={impl}"]
    try:
      runpy.run_path(train_py, run_name="__main__")
    except SystemExit as exit:
      assert not exit.code, exit.code

    import numpy as np
    from msjax.inference import Predictor
    predictor = Predictor.from_checkpoint(workdir)
    image = (np.random.default_rng(0).uniform(size=(30, 44, 3)) * 255).astype(np.uint8)
    depth = predictor(image, anchor=4.0)
    print("RESULT " + json.dumps(dict(
        resolved=resolved, cpu_error=cpu_error, shape=list(depth.shape),
        finite=float(np.isfinite(depth).mean()), nonnegative=bool((depth >= 0).all()),
        predictor_impl=predictor.model.impl,
        kernels_imported=[m for m in sys.modules if m.startswith("msjax.kernels")])))
""")


@pytest.mark.parametrize("impl", ["reference", "auto"])
def test_train_and_predict_without_msjax_kernels(tmp_path, impl, cache_dir):
  config_path = write_tiny_config(tmp_path)
  script = tmp_path / "without_kernels.py"
  script.write_text(SCRIPT)
  workdir = tmp_path / "run"
  proc = subprocess.run([sys.executable, str(script), config_path, str(workdir), TRAIN, impl],
                        cwd=REPO, env=environment(1, cache_dir), capture_output=True,
                        text=True, timeout=900)
  assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
  line = [l for l in proc.stdout.splitlines() if l.startswith("RESULT ")][-1]
  result = json.loads(line[len("RESULT "):])
  assert result["resolved"] == "reference"
  assert "msjax's CPU kernels cannot be imported" in result["cpu_error"]
  assert result["shape"] == [30, 44]
  assert result["finite"] > 0.5 and result["nonnegative"]
  assert result["predictor_impl"] == "reference"
  assert result["kernels_imported"] == []
  assert os.path.isdir(workdir / "checkpoints")
