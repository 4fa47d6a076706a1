"""``loop export``: ONNX model + sidecar; the LOOP decode is ``loop_core.export.postprocess``."""

from __future__ import annotations

HELP = "export a trained LOOP model to ONNX (decode + bin-aware NMS in loop_core.export.postprocess)"


def compare_with_onnxruntime(model, onnx_path, meta, height: int, width: int,
                             seed: int = 0) -> tuple[float, int]:
    """``(max |obb difference|, number of oriented predictions)``, PyTorch vs onnxruntime, on one
    random image (infinite difference when the two disagree on the number of detections)."""
    import numpy as np
    import onnxruntime as ort
    import torch

    from loop_core.export import postprocess

    image = torch.from_numpy(np.random.default_rng(seed).random((3, height, width), dtype=np.float32))
    with torch.no_grad():
        ref = model([image])[0]
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    boxes, labels, scores = session.run(None, {"image": image.numpy()})
    if len(boxes) != len(ref["boxes"]):
        return float("inf"), len(ref["boxes"])
    a = postprocess(boxes, labels, scores, meta)
    b = postprocess(ref["boxes"].numpy(), ref["labels"].numpy(), ref["scores"].numpy(), meta)
    if len(a["obb"]) != len(b["obb"]):
        return float("inf"), len(b["obb"])
    return (float(np.abs(a["obb"] - b["obb"]).max()) if len(a["obb"]) else 0.0), len(b["obb"])


def main(cfg) -> int:
    from loop_core.export import export_onnx, sidecar_path
    from loop_core.model_io import load_model

    model, _, meta = load_model(cfg.checkpoint)
    path = export_onnx(model, meta, cfg.out, int(cfg.height), int(cfg.width), int(cfg.opset))
    print(f"wrote {path} and {sidecar_path(path)}")
    if cfg.check:
        diff, n = compare_with_onnxruntime(model, path, meta, int(cfg.height), int(cfg.width))
        print(f"onnxruntime vs PyTorch on a random image: {n} oriented predictions, "
              f"max |obb difference| = {diff:.2e}")
        if not diff < 1e-2:
            print("the exported graph does not reproduce the PyTorch model", flush=True)
            return 1
    return 0
