"""Module 4: aircraft part segmentation with torchvision Mask R-CNN (paper section 3.4).

Four part classes (left wing, right wing, fuselage, tail) plus background. Two backbones:

- ``resnet50``: ResNet-50-FPN, the paper's network (torchvision ``maskrcnn_resnet50_fpn``). It starts
  from COCO weights when the user has torchvision's file in the torch hub cache (``torch.hub.get_dir()``,
  the path torchvision itself loads from), never downloading; otherwise from scratch.
- ``mobilenet_v3_small`` (default, for CPU): MobileNetV3-Small features with a 64-channel FPN and
  slim box/mask heads, ~2.3 M parameters, ~5 MB on disk in half precision. ImageNet weights are used
  when present in the same cache, else it trains from scratch (enough for the simulated aircraft).

Models are saved as a plain dict (config + half-precision state dict) and loaded with
``torch.load(..., weights_only=True)``. :func:`segment_parts` turns a model's instances into the
``parts/mask`` label image (0 background, 1..4 :class:`~wing_inspection.core.parts.Part`).
"""

from __future__ import annotations

import dataclasses
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.device import resolve_device
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.errors import WingInspectionError

NUM_CLASSES = 1 + len(AIRCRAFT_PARTS)
MODEL_FORMAT = "wing_inspection.segmenter/1"
ARCHS = ("mobilenet_v3_small", "resnet50")


class SegmentationError(WingInspectionError):
    """Bad model file, COCO set or image for the part segmenter."""


@dataclass(frozen=True)
class SegmentationConfig:
    """Inference options of the part segmenter (ROS parameters of segmentation_node, CLI options)."""

    model_path: str = field(default="", metadata={
        "help": "segmenter weights (.pt from wing-inspect train-segmenter); empty: the model shipped for the simulator"})
    score_threshold: float = field(default=0.5, metadata={"help": "drop instances scoring below this"})
    mask_threshold: float = field(default=0.5, metadata={"help": "mask probability that counts as the part"})
    resize_long_edge: int = field(default=0, metadata={
        "help": "network input long edge in px (0: the size the model was trained at)"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})
    threads: int = field(default=0, metadata={"help": "CPU threads for torch (0: leave torch's default)"})


@dataclass(frozen=True)
class ModelSpec:
    """What a saved segmenter is: architecture and input size."""

    arch: str = "mobilenet_v3_small"
    fpn_channels: int = 64
    min_size: int = 384
    max_size: int = 512


def shipped_model_path() -> Path:
    """The small segmenter trained on the simulator's aircraft (``models/segmenter_sim.pt``)."""
    from wing_inspection.paths import share_dir

    return share_dir("models") / "segmenter_sim.pt"


# ----------------------------------------------------------------------------------------------- model


def _hub_file(url: str) -> Path:
    import torch

    return Path(torch.hub.get_dir()) / "checkpoints" / os.path.basename(url)


def local_pretrained_weights(arch: str) -> Path | None:
    """torchvision's pretrained file for ``arch`` if it is already in the torch hub cache (no download)."""
    from torchvision.models import MobileNet_V3_Small_Weights
    from torchvision.models.detection import MaskRCNN_ResNet50_FPN_Weights

    url = (MaskRCNN_ResNet50_FPN_Weights.COCO_V1.url if arch == "resnet50"
           else MobileNet_V3_Small_Weights.IMAGENET1K_V1.url)
    path = _hub_file(url)
    return path if path.is_file() else None


def _load_matching(module: Any, state: dict) -> int:
    """Load the tensors of ``state`` whose name and shape match; returns how many were loaded."""
    own = module.state_dict()
    keep = {k: v for k, v in state.items() if k in own and own[k].shape == v.shape}
    module.load_state_dict(keep, strict=False)
    return len(keep)


def build_model(spec: ModelSpec, pretrained: str | Path | None = None) -> Any:
    """A Mask R-CNN for the four parts; ``pretrained``: a torchvision weights file to start from."""
    import torch
    from torch import nn

    if spec.arch not in ARCHS:
        raise SegmentationError(f"unknown segmenter arch {spec.arch!r}; choose one of {', '.join(ARCHS)}")
    if spec.arch == "resnet50":
        from torchvision.models.detection import maskrcnn_resnet50_fpn

        model = maskrcnn_resnet50_fpn(weights=None, weights_backbone=None, num_classes=NUM_CLASSES,
                                      min_size=spec.min_size, max_size=spec.max_size)
        if pretrained:
            _load_matching(model, torch.load(pretrained, map_location="cpu", weights_only=True))
        return model

    from torchvision.models import mobilenet_v3_small
    from torchvision.models.detection import MaskRCNN
    from torchvision.models.detection.backbone_utils import BackboneWithFPN
    from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
    from torchvision.models.detection.mask_rcnn import MaskRCNNHeads, MaskRCNNPredictor
    from torchvision.models.detection.rpn import AnchorGenerator, RPNHead
    from torchvision.ops import MultiScaleRoIAlign

    net = mobilenet_v3_small(weights=None, norm_layer=nn.BatchNorm2d)
    if pretrained:
        _load_matching(net, torch.load(pretrained, map_location="cpu", weights_only=True))
    c = spec.fpn_channels
    # strides 4, 8, 16, 32 of MobileNetV3-Small's features (+ max-pool level from the FPN)
    return_layers = {"1": "0", "3": "1", "8": "2", "12": "3"}
    backbone = BackboneWithFPN(net.features, return_layers, [16, 24, 48, 576], c)
    anchors = AnchorGenerator(sizes=((16,), (32,), (64,), (128,), (256,)),
                              aspect_ratios=((0.25, 0.5, 1.0, 2.0, 4.0),) * 5)
    box_pool = MultiScaleRoIAlign(["0", "1", "2", "3"], 7, 2)
    mask_pool = MultiScaleRoIAlign(["0", "1", "2", "3"], 14, 2)
    return MaskRCNN(
        backbone, num_classes=None, min_size=spec.min_size, max_size=spec.max_size,
        rpn_anchor_generator=anchors, rpn_head=RPNHead(c, 5),
        rpn_pre_nms_top_n_train=600, rpn_post_nms_top_n_train=300,
        rpn_pre_nms_top_n_test=300, rpn_post_nms_top_n_test=100,
        box_roi_pool=box_pool, box_head=TwoMLPHead(c * 49, 256), box_predictor=FastRCNNPredictor(256, NUM_CLASSES),
        box_batch_size_per_image=128, box_detections_per_img=20,
        mask_roi_pool=mask_pool, mask_head=MaskRCNNHeads(c, [c, c, c, c], 1),
        mask_predictor=MaskRCNNPredictor(c, c, NUM_CLASSES))


def save_model(model: Any, spec: ModelSpec, path: str | Path, metadata: dict | None = None) -> Path:
    """Write the model as ``{format, spec, metadata, state_dict (float16)}``; loadable with weights_only."""
    import torch

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    state = {k: (v.detach().half() if v.is_floating_point() else v.detach()).cpu().clone()
             for k, v in model.state_dict().items()}
    blob = {"format": MODEL_FORMAT, "spec": dataclasses.asdict(spec), "metadata": dict(metadata or {}),
            "state_dict": state}
    tmp = path.with_suffix(path.suffix + ".tmp")
    torch.save(blob, tmp)
    tmp.replace(path)
    return path


def load_model(path: str | Path, device: str = "cpu") -> tuple[Any, ModelSpec, dict]:
    """Load a segmenter written by :func:`save_model` (``weights_only=True``) in eval mode."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise SegmentationError(f"segmenter weights {path} not found (parameter model_path); train one with "
                                "`wing-inspect train-segmenter COCO_JSON IMAGES --out DIR`")
    try:
        blob = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - torch raises many kinds on a corrupt file
        raise SegmentationError(f"segmenter weights {path} cannot be read: {err}") from err
    if not isinstance(blob, dict) or blob.get("format") != MODEL_FORMAT:
        raise SegmentationError(f"{path} is not a wing_inspection segmenter (format {MODEL_FORMAT!r} expected)")
    spec = ModelSpec(**blob["spec"])
    model = build_model(spec)
    own = model.state_dict()
    state = {k: v.to(own[k].dtype) for k, v in blob["state_dict"].items() if k in own}
    missing = set(own) - set(state)
    if missing:
        raise SegmentationError(f"{path} lacks {len(missing)} tensors of a {spec.arch} segmenter, "
                                f"e.g. {sorted(missing)[0]}")
    model.load_state_dict(state)
    model.to(device).eval()
    return model, spec, blob.get("metadata", {})


# ------------------------------------------------------------------------------------------- inference


@dataclass
class Instance:
    """One detected part instance."""

    part: Part
    score: float
    box: tuple[float, float, float, float]   # x0 y0 x1 y1 px
    area_px: int

    def to_dict(self) -> dict:
        return {"part": self.part.label, "score": round(self.score, 4), "box": [round(v, 1) for v in self.box],
                "area_px": self.area_px}


@dataclass
class PartSegmentation:
    """Label mask (0 background, 1..4 parts) and the instances it was painted from."""

    label: np.ndarray
    instances: list[Instance]


def as_rgb(image: np.ndarray) -> np.ndarray:
    """uint8 H x W x 3 from gray / RGB / RGBA; refuses empty or non-image arrays."""
    a = np.asarray(image)
    if a.size == 0 or a.ndim not in (2, 3) or min(a.shape[:2]) < 8:
        raise SegmentationError(f"image of shape {a.shape} is empty or too small to segment")
    if a.dtype != np.uint8:
        raise SegmentationError(f"image dtype {a.dtype} not supported; give uint8 (convert with io.convert)")
    if a.ndim == 2:
        return np.repeat(a[:, :, None], 3, axis=2)
    if a.shape[2] == 1:
        return np.repeat(a, 3, axis=2)
    if a.shape[2] == 4:
        return a[:, :, :3]
    if a.shape[2] != 3:
        raise SegmentationError(f"image with {a.shape[2]} channels not supported")
    return a


def to_tensor(rgb: np.ndarray, device: str = "cpu") -> Any:
    import torch

    return torch.from_numpy(np.require(rgb, requirements=["C", "W"])).to(device).permute(2, 0, 1).float().div_(255.0)


def label_from_output(output: dict, shape: tuple[int, int], score_threshold: float = 0.5,
                      mask_threshold: float = 0.5) -> PartSegmentation:
    """Paint the instances of a Mask R-CNN output: each pixel takes the part of highest score x mask prob."""
    import torch

    h, w = shape
    scores = output["scores"].detach().float().cpu()
    keep = scores >= score_threshold
    label = np.zeros((h, w), np.uint8)
    instances: list[Instance] = []
    if not bool(keep.any()):
        return PartSegmentation(label, instances)
    probs = output["masks"][keep, 0].detach().float().cpu()          # N x H x W
    labels = output["labels"][keep].cpu().numpy()
    boxes = output["boxes"][keep].detach().float().cpu().numpy()
    weighted = probs * scores[keep][:, None, None]
    best = torch.argmax(weighted, dim=0).numpy()
    fg = (probs.max(dim=0).values >= mask_threshold).numpy()
    parts = labels[best]
    label[fg] = parts[fg].astype(np.uint8)
    for i, (lab, sc, box) in enumerate(zip(labels, scores[keep].numpy(), boxes, strict=True)):
        instances.append(Instance(Part(int(lab)), float(sc), tuple(float(v) for v in box),
                                  int(np.count_nonzero(fg & (best == i)))))
    return PartSegmentation(label, instances)


class PartSegmenter:
    """A loaded segmenter: ``segment(image) -> PartSegmentation``."""

    def __init__(self, cfg: SegmentationConfig = SegmentationConfig()) -> None:
        import torch

        if cfg.threads > 0:
            torch.set_num_threads(cfg.threads)
        self.cfg = cfg
        self.device = resolve_device(cfg.device, SegmentationError)
        path = Path(cfg.model_path) if cfg.model_path else shipped_model_path()
        self.model, self.spec, self.metadata = load_model(path, self.device)
        self.path = path
        if cfg.resize_long_edge > 0:
            self.model.transform.max_size = int(cfg.resize_long_edge)
            self.model.transform.min_size = (int(round(cfg.resize_long_edge * self.spec.min_size / self.spec.max_size)),)

    def segment(self, image: np.ndarray) -> PartSegmentation:
        return self.segment_batch([image])[0]

    def segment_batch(self, images: list[np.ndarray]) -> list[PartSegmentation]:
        import torch

        rgbs = [as_rgb(im) for im in images]
        with torch.inference_mode():
            outputs = self.model([to_tensor(rgb, self.device) for rgb in rgbs])
        return [label_from_output(o, rgb.shape[:2], self.cfg.score_threshold, self.cfg.mask_threshold)
                for o, rgb in zip(outputs, rgbs, strict=True)]


def segment_parts(image: np.ndarray, segmenter: PartSegmenter | None = None,
                  cfg: SegmentationConfig = SegmentationConfig()) -> tuple[np.ndarray, list[Instance]]:
    """``image -> (label mask H x W uint8, instances)``; builds a segmenter from ``cfg`` when none is given."""
    seg = (segmenter or PartSegmenter(cfg)).segment(image)
    return seg.label, seg.instances


def masked_image(rgb: np.ndarray, label: np.ndarray) -> np.ndarray:
    """The paper's ROI image: background and clutter black, the aircraft parts kept."""
    out = np.array(rgb, copy=True)
    out[label == 0] = 0
    return out


def overlay(rgb: np.ndarray, label: np.ndarray, alpha: float = 0.45) -> np.ndarray:
    """Colour overlay of a label mask (paper Fig. 15)."""
    colors = np.array([[0, 0, 0], [230, 60, 60], [60, 120, 230], [240, 200, 40], [60, 200, 90]], np.float32)
    out = rgb.astype(np.float32)
    fg = label > 0
    out[fg] = (1 - alpha) * out[fg] + alpha * colors[label[fg]]
    res = out.clip(0, 255).astype(np.uint8)
    for p in AIRCRAFT_PARTS:
        cnts, _ = cv2.findContours((label == int(p)).astype(np.uint8), cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(res, cnts, -1, tuple(int(v) for v in colors[int(p)]), 1)
    return res
