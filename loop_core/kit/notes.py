"""What a detector plugin says to its user through the contract's ``training_note``
(:mod:`loop_core.contracts`): one wording for every bundled plugin."""

from __future__ import annotations


def gpu_detector_note(what: str, speed: str, on_cpu: str) -> str:
    """The warning that ``what`` is a GPU detector being trained on a CPU.

    :param what: the detector, as the user knows it (``"ssd300_vgg16"``).
    :param speed: its measured training speed on a 2-core CPU (``"about 0.5 images/s"``;
        BENCHMARKS.md holds the figure).
    :param on_cpu: what to use on a CPU instead (``"detector=ssdlite or yolov3_tiny (the CPU
        detector)"``).
    """
    return (f"{what} is a GPU detector: on a 2-core CPU it trains at {speed} (BENCHMARKS.md), "
            f"so a CPU budget of minutes leaves it a model that finds little. On a CPU use "
            f"{on_cpu}; on a GPU add train=gpu.")
