"""Inference helpers live in loop_core.inference: predicting never imports the training module."""

from __future__ import annotations

import subprocess
import sys


def test_prediction_does_not_import_the_training_module():
    script = (
        "import sys\n"
        "import loop_core.inference, loop_core.methods, loop_core.model_io, loop_core.export\n"
        "import loop_core.commands.predict, loop_core.commands.eval\n"
        "from loop_core.methods import predict_frames\n"
        "print('loop_core.train' in sys.modules)\n")
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False", "a prediction module imports loop_core.train"


def test_the_old_names_still_import_from_train():
    from loop_core import inference, train

    assert train.read_image is inference.read_image
    assert train.predict_oriented is inference.predict_oriented
    assert train.bgr_to_tensor is inference.bgr_to_tensor
