"""``loop export``: ONNX model + sidecar; the LOOP decode is ``loop_core.export.postprocess``."""

from __future__ import annotations

HELP = "export a trained LOOP model to ONNX (decode + bin-aware NMS in loop_core.export.postprocess)"


def compare_with_onnxruntime(model, onnx_path, meta, height: int, width: int,
                             seed: int = 0, image_path=None, wrapper=None) -> tuple[float, int]:
    """``(max |obb difference|, number of oriented predictions)``, PyTorch vs onnxruntime, on one
    image: ``image_path`` (resized to ``width x height``) or a random one (infinite difference
    when the two disagree on the number of detections).

    :param meta: the sidecar (:func:`loop_core.export.load_sidecar`): the ONNX side's decode.
    :param wrapper: the checkpoint's own wrapper (with its pose stage), for the PyTorch side's
        decode, so that a sidecar or templates file that is not the model's shows as a
        difference; ``None``: the PyTorch side is decoded with ``meta`` too (the graphs alone
        are compared).

    The box stage is compared on its own: both sides decode without it, and the sidecar's stage
    moves the PyTorch side's boxes as the checkpoint's does (to rounding). Through it the graph's
    boxes would differ by more than the graph's own rounding: it reads a crop that is several
    image pixels a crop pixel, so 3e-4 px in a box is up to 0.04 px out of it.
    """
    import numpy as np
    import onnxruntime as ort
    import torch

    from loop_core.device import model_device
    from loop_core.export import sidecar_wrapper

    bgr = None
    if image_path is not None:
        import cv2

        from loop_core.inference import bgr_to_tensor, read_image

        bgr = cv2.resize(read_image(image_path), (width, height))
        image = bgr_to_tensor(bgr)
    else:
        image = torch.from_numpy(np.random.default_rng(seed).random((3, height, width),
                                                                    dtype=np.float32))
    with torch.no_grad():
        ref = {k: v.cpu() for k, v in model([image.to(model_device(model))])[0].items()}
    session = ort.InferenceSession(str(onnx_path), providers=["CPUExecutionProvider"])
    boxes, labels, scores = session.run(None, {"image": image.numpy()})
    if len(boxes) != len(ref["boxes"]):
        return float("inf"), len(ref["boxes"])
    # on a real frame the pose stage runs too (templates from the sidecar's .pose.npz)
    exported = sidecar_wrapper(meta, pose=bgr is not None)
    reference = exported if wrapper is None else wrapper
    theirs, mine = exported.boxes, reference.boxes
    exported.boxes = reference.boxes = None
    try:
        a = exported.decode(boxes, labels, scores, image=bgr)
        raw = (ref["boxes"].numpy(), ref["labels"].numpy(), ref["scores"].numpy())
        b = reference.decode(*raw, image=bgr)
    finally:
        exported.boxes, reference.boxes = theirs, mine
    if len(a["obb"]) != len(b["obb"]):
        return float("inf"), len(b["obb"])
    diff = set_difference(a["obb"], a["cls"], b["obb"], b["cls"])
    if wrapper is not None and bgr is not None and len(b["obb"]):
        if (theirs is None) != (mine is None):
            return float("inf"), len(b["obb"])  # one side has a box stage, the other none
        if theirs is not None:
            diff = max(diff, float(np.abs(theirs.refine_boxes(bgr, b["obb"])
                                          - mine.refine_boxes(bgr, b["obb"])).max()))
    return diff, len(b["obb"])


def set_difference(obb_a, cls_a, obb_b, cls_b) -> float:
    """The largest difference between two sets of oriented detections, in whatever order each
    lists them: every detection of one set is paired with the closest of the same class in the
    other (the largest ``|obb difference|``, px and radians), and the worst pair counts (0 for
    two empty sets, infinite when a detection has no partner). Two detections whose scores tie
    to 1e-7 can come out of the two runtimes in either order, so an element-wise comparison
    would see the order, not the outputs.

    :param obb_a: / :param obb_b: ``(N, 5)``; :param cls_a: / :param cls_b: ``(N,)``.
    """
    import numpy as np

    obb_a, obb_b = np.asarray(obb_a, float).reshape(-1, 5), np.asarray(obb_b, float).reshape(-1, 5)
    cls_a, cls_b = np.asarray(cls_a).ravel(), np.asarray(cls_b).ravel()
    if len(obb_a) == 0 and len(obb_b) == 0:
        return 0.0
    gap = np.abs(obb_a[:, None, :] - obb_b[None, :, :]).max(axis=2)
    gap[cls_a[:, None] != cls_b[None, :]] = np.inf
    if gap.size == 0:
        return float("inf")
    return float(max(gap.min(axis=1).max(), gap.min(axis=0).max()))


def main(cfg) -> int:
    from loop_core.export import (INPUT_HW, boxes_path, export_onnx, graph_views, pose_path,
                                  sidecar_path, traced_input_hw)
    from loop_core.model_io import load_model

    from loop_core.device import announce

    announce()
    model, wrapper, meta = load_model(cfg.checkpoint)
    pose = None if wrapper.pose is None else wrapper.pose.state()
    boxes = None if wrapper.boxes is None else wrapper.boxes.state()
    path = export_onnx(model, meta, cfg.out, int(cfg.height), int(cfg.width), int(cfg.opset),
                       pose=pose, boxes=boxes)
    print(f"wrote {path} and {sidecar_path(path)}")
    runs = graph_views({INPUT_HW: traced_input_hw(model, int(cfg.height), int(cfg.width))},
                       wrapper.config.views)
    if tuple(runs) != tuple(wrapper.config.views):
        print(f"views: the graph is traced at {int(cfg.height)}x{int(cfg.width)} (H x W) and "
              f"cannot run the model's quarter turns ({', '.join(wrapper.config.views)}): through "
              f"it each image is also seen {', '.join(runs) or 'in no other view'} only; the "
              f"checkpoint runs them all")
    if pose is not None:
        print(f"wrote {pose_path(path)} (the pose stage's templates: pass image= to "
              f"loop_core.export.postprocess)")
    if boxes is not None:
        print(f"wrote {boxes_path(path)} (the box stage's network: it runs in PyTorch with "
              f"image= in loop_core.export.postprocess"
              f"{'' if wrapper.refines_boxes else '; switched off, as in the checkpoint'})")
    if cfg.check:
        from loop_core.export import load_sidecar

        image = cfg.get("check_image")
        # the ONNX side decodes with what was written; the PyTorch side with the checkpoint's
        diff, n = compare_with_onnxruntime(model, path, load_sidecar(path), int(cfg.height),
                                           int(cfg.width), image_path=image, wrapper=wrapper)
        print(f"onnxruntime vs PyTorch on {image or 'a random image'}: {n} oriented "
              f"predictions, max |obb difference| = {diff:.2e}")
        if n == 0:
            print("  (nothing was detected, so nothing was compared: give check_image=<a frame "
                  "with parts> for a check that means something)")
        if not diff < 1e-2:
            print("the exported graph does not reproduce the PyTorch model", flush=True)
            return 1
    return 0
