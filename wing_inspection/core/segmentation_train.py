"""Training and evaluation of the part segmenter (paper section 3.4, Fig. 16).

The paper's recipe: labelled images augmented about 5x by zoom, translation and mirror (mirroring swaps
the left and right wing labels), shuffled and split 70/30, trained several times keeping the best run.
We add photometric jitter and report per-part mask IoU and COCO-style mask AP instead of "accuracy".

A COCO file is read by category *name* (``left_wing``, ``right_wing``, ``fuselage``, ``tail``; spaces or
capitals allowed), so ids may differ from ours; anything else is refused with the entry named.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from wing_inspection.core.device import resolve_device
from wing_inspection.core.parts import AIRCRAFT_PARTS, Part
from wing_inspection.core.segmentation import (
    ModelSpec,
    SegmentationError,
    build_model,
    local_pretrained_weights,
    save_model,
    to_tensor,
)
from wing_inspection.core.segmentation_metrics import evaluate_model


@dataclass(frozen=True)
class TrainConfig:
    """Options of ``wing-inspect train-segmenter``."""

    arch: str = field(default="mobilenet_v3_small", metadata={"help": "mobilenet_v3_small (CPU) or resnet50 (paper)"})
    min_size: int = field(default=384, metadata={"help": "network input short edge (px)"})
    max_size: int = field(default=512, metadata={"help": "network input long edge (px)"})
    epochs: int = field(default=30, metadata={"help": "passes over the (freshly augmented) training split"})
    runs: int = field(default=1, metadata={"help": "independent runs; the best by validation IoU is kept"})
    batch_size: int = field(default=4, metadata={"help": "images per step"})
    lr: float = field(default=2e-3, metadata={"help": "AdamW learning rate (cosine decay)"})
    weight_decay: float = field(default=1e-4, metadata={"help": "AdamW weight decay"})
    val_fraction: float = field(default=0.3, metadata={"help": "share of images held out (paper: 70/30)"})
    eval_every: int = field(default=5, metadata={"help": "validate every this many epochs (and at the end)"})
    max_steps: int = field(default=0, metadata={"help": "stop each run after this many steps (0: no limit)"})
    mirror: bool = field(default=True, metadata={"help": "mirror augmentation (swaps left and right wing)"})
    zoom: tuple[float, float] = field(default=(0.75, 1.35), metadata={"help": "zoom range"})
    shift: float = field(default=0.15, metadata={"help": "translation, share of the image size"})
    photometric: bool = field(default=True, metadata={"help": "brightness/contrast/colour/noise jitter"})
    pretrained: str = field(default="auto", metadata={
        "help": "auto (torchvision's file if in the torch hub cache), none, or a weights file path"})
    seed: int = field(default=0, metadata={"help": "seed of split, augmentation and initialisation"})
    threads: int = field(default=0, metadata={"help": "torch CPU threads (0: torch's default)"})
    device: str = field(default="auto", metadata={"help": "cpu, cuda or auto"})


# ------------------------------------------------------------------------------------------------ COCO


@dataclass
class Sample:
    """One image of a COCO set with its instances as (part, mask)."""

    path: Path
    image_id: int
    height: int
    width: int
    parts: list[Part]
    polygons: list[list[np.ndarray]]

    def masks(self) -> np.ndarray:
        out = np.zeros((len(self.parts), self.height, self.width), np.uint8)
        for i, polys in enumerate(self.polygons):
            cv2.fillPoly(out[i], [np.round(p).astype(np.int32) for p in polys], 1)
        return out

    def label(self) -> np.ndarray:
        """Semantic label mask: larger instances first, so small parts stay on top."""
        masks = self.masks()
        lab = np.zeros((self.height, self.width), np.uint8)
        for i in np.argsort([-int(np.count_nonzero(m)) for m in masks], kind="stable"):
            lab[masks[i] > 0] = int(self.parts[i])
        return lab

    def image(self) -> np.ndarray:
        bgr = cv2.imread(str(self.path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise SegmentationError(f"image {self.path} (COCO image id {self.image_id}) cannot be read")
        if bgr.shape[:2] != (self.height, self.width):
            raise SegmentationError(f"image {self.path} is {bgr.shape[1]}x{bgr.shape[0]} but the COCO file says "
                                    f"{self.width}x{self.height}")
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def _part_for_category(cat: dict) -> Part:
    name = str(cat.get("name", "")).strip().lower().replace(" ", "_").replace("-", "_")
    try:
        part = Part.from_label(name)
    except ValueError:
        part = Part.BACKGROUND
    if part == Part.BACKGROUND:
        known = ", ".join(p.label for p in AIRCRAFT_PARTS)
        raise SegmentationError(f"COCO category id {cat.get('id')} name {cat.get('name')!r} is not an aircraft part "
                                f"({known})")
    return part


def load_coco(json_path: str | Path, images_dir: str | Path | None = None) -> list[Sample]:
    """Read a COCO instance-segmentation file (polygons or uncompressed RLE-free polygons only).

    ``images_dir``: folder the ``file_name`` entries are relative to (default: the JSON's folder).
    """
    json_path = Path(json_path)
    try:
        coco = json.loads(json_path.read_text())
    except FileNotFoundError:
        raise SegmentationError(f"COCO file {json_path} not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as err:
        raise SegmentationError(f"COCO file {json_path} is not valid JSON: {err}") from None
    for key in ("images", "annotations", "categories"):
        if not isinstance(coco.get(key), list):
            raise SegmentationError(f"COCO file {json_path} has no {key!r} list")
    root = Path(images_dir) if images_dir else json_path.parent
    cats = {c.get("id"): _part_for_category(c) for c in coco["categories"]}
    samples: dict[int, Sample] = {}
    for im in coco["images"]:
        try:
            iid, fname, h, w = im["id"], im["file_name"], int(im["height"]), int(im["width"])
        except (KeyError, TypeError, ValueError):
            raise SegmentationError(f"COCO image entry {im!r} lacks id, file_name, height or width") from None
        path = root / fname
        if not path.is_file() and (root / "images" / Path(fname).name).is_file():
            path = root / "images" / Path(fname).name
        if not path.is_file():
            raise SegmentationError(f"COCO image id {iid}: file {path} not found (give the images folder)")
        samples[iid] = Sample(path, iid, h, w, [], [])
    for ann in coco["annotations"]:
        aid = ann.get("id")
        if ann.get("category_id") not in cats:
            raise SegmentationError(f"COCO annotation id {aid}: unknown category_id {ann.get('category_id')!r}")
        if ann.get("image_id") not in samples:
            raise SegmentationError(f"COCO annotation id {aid}: unknown image_id {ann.get('image_id')!r}")
        s = samples[ann["image_id"]]
        seg = ann.get("segmentation")
        if ann.get("iscrowd", 0) or not isinstance(seg, list):
            raise SegmentationError(f"COCO annotation id {aid}: only polygon segmentations are supported "
                                    f"(got {type(seg).__name__}{', iscrowd' if ann.get('iscrowd') else ''})")
        polys = []
        for j, poly in enumerate(seg):
            arr = np.asarray(poly, dtype=np.float64) if isinstance(poly, list) else np.zeros(0)
            if arr.ndim != 1 or arr.size < 6 or arr.size % 2 or not np.all(np.isfinite(arr)):
                raise SegmentationError(f"COCO annotation id {aid} (image {s.path.name}): polygon {j} is broken "
                                        f"({arr.size} coordinates; need an even number >= 6 of finite values)")
            pts = arr.reshape(-1, 2)
            if (pts < -1).any() or (pts[:, 0] > s.width + 1).any() or (pts[:, 1] > s.height + 1).any():
                raise SegmentationError(f"COCO annotation id {aid} (image {s.path.name}): polygon {j} leaves the "
                                        f"{s.width}x{s.height} image")
            polys.append(pts)
        if not polys:
            raise SegmentationError(f"COCO annotation id {aid} (image {s.path.name}): empty segmentation")
        s.parts.append(cats[ann["category_id"]])
        s.polygons.append(polys)
    if not samples:
        raise SegmentationError(f"COCO file {json_path} lists no images")
    return [samples[k] for k in sorted(samples)]


# ---------------------------------------------------------------------------------------- augmentation


def mirror(image: np.ndarray, masks: np.ndarray, parts: list[Part]) -> tuple[np.ndarray, np.ndarray, list[Part]]:
    """Left-right mirror: pixels flipped, and the left and right wing labels swapped."""
    return (np.ascontiguousarray(image[:, ::-1]), np.ascontiguousarray(masks[:, :, ::-1]),
            [p.mirrored() for p in parts])


def mirror_label(label: np.ndarray) -> np.ndarray:
    """The label mask of a mirrored image."""
    lut = np.array([int(Part(v).mirrored()) if v <= max(Part) else v for v in range(256)], np.uint8)
    return lut[label[:, ::-1]]


def augment(image: np.ndarray, masks: np.ndarray, parts: list[Part], rng: np.random.Generator,
            cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray, list[Part]]:
    """Zoom + translation (one affine warp), mirror, photometric jitter; drops instances left < 20 px."""
    h, w = image.shape[:2]
    if cfg.mirror and rng.random() < 0.5:
        image, masks, parts = mirror(image, masks, parts)
    s = float(np.exp(rng.uniform(np.log(cfg.zoom[0]), np.log(cfg.zoom[1]))))
    tx, ty = rng.uniform(-cfg.shift, cfg.shift) * w, rng.uniform(-cfg.shift, cfg.shift) * h
    A = np.array([[s, 0, (1 - s) * w / 2 + tx], [0, s, (1 - s) * h / 2 + ty]])
    if abs(s - 1) > 1e-3 or abs(tx) > 0.5 or abs(ty) > 0.5:
        border = tuple(int(v) for v in image.reshape(-1, 3)[rng.integers(0, h * w)])
        image = cv2.warpAffine(image, A, (w, h), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                               borderValue=border)
        masks = np.stack([cv2.warpAffine(m, A, (w, h), flags=cv2.INTER_NEAREST) for m in masks]) if len(masks) \
            else masks
    if cfg.photometric:
        img = image.astype(np.float32)
        img = img * rng.uniform(0.7, 1.3) + rng.uniform(-20, 20)                 # exposure
        mean = img.mean()
        img = (img - mean) * rng.uniform(0.75, 1.3) + mean                      # contrast
        gray = img.mean(axis=2, keepdims=True)
        img = gray + (img - gray) * rng.uniform(0.6, 1.4)                       # saturation
        img = img * rng.uniform(0.9, 1.1, 3)                                    # white balance
        img += rng.normal(0, rng.uniform(0, 4), img.shape)                      # sensor noise
        image = img.clip(0, 255).astype(np.uint8)
    keep = [i for i in range(len(parts)) if masks[i].sum() >= 20]
    return image, masks[keep] if len(masks) else masks, [parts[i] for i in keep]


def _target(masks: np.ndarray, parts: list[Part], device: str) -> dict:
    import torch

    boxes = []
    for m in masks:
        ys, xs = np.nonzero(m)
        boxes.append([xs.min(), ys.min(), xs.max() + 1, ys.max() + 1])
    return {"boxes": torch.tensor(np.array(boxes, np.float32).reshape(-1, 4), device=device),
            "labels": torch.tensor([int(p) for p in parts], dtype=torch.int64, device=device),
            "masks": torch.from_numpy(masks.astype(np.uint8)).to(device)}


# ------------------------------------------------------------------------------------------ evaluation


# -------------------------------------------------------------------------------------------- training


def split(samples: list[Sample], val_fraction: float, seed: int) -> tuple[list[Sample], list[Sample]]:
    """Shuffled train/validation split (paper: 70/30); at least one image on each side."""
    if len(samples) < 2:
        raise SegmentationError(f"need at least 2 labelled images to train and validate, got {len(samples)}")
    order = np.random.default_rng(seed).permutation(len(samples))
    n_val = min(max(1, int(round(val_fraction * len(samples)))), len(samples) - 1)
    return [samples[i] for i in order[n_val:]], [samples[i] for i in order[:n_val]]


def _freeze_bn(model: Any) -> None:
    from torch import nn

    for m in model.modules():
        if isinstance(m, nn.modules.batchnorm._BatchNorm):
            m.eval()


def plot_history(history: list[dict], path: Path) -> Path:
    """Loss curves per run and the validation IoU (paper Fig. 16)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for run in history:
        steps = np.array(run["steps"])
        if len(steps):
            loss = np.array(run["loss"])
            k = max(1, len(loss) // 50)
            smooth = np.convolve(loss, np.ones(k) / k, mode="valid")
            axes[0].plot(steps[k - 1:], smooth, label=f"run {run['run']} train")
        if run["val"]:
            axes[0].plot([v["step"] for v in run["val"]], [v["val_loss"] for v in run["val"]], "o--",
                         label=f"run {run['run']} validation")
            axes[1].plot([v["epoch"] for v in run["val"]], [v["mean_iou"] for v in run["val"]], "o-",
                         label=f"run {run['run']}")
    axes[0].set(xlabel="step", ylabel="Mask R-CNN loss (sum)", title="training and validation loss", yscale="log")
    axes[1].set(xlabel="epoch", ylabel="mean part IoU", title="validation IoU", ylim=(0, 1))
    for ax in axes:
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _val_loss(model: Any, samples: list[Sample], device: str) -> float:
    import torch

    model.train()
    _freeze_bn(model)
    total = 0.0
    with torch.no_grad():
        for s in samples:
            masks = s.masks()
            keep = [i for i in range(len(masks)) if masks[i].sum() >= 20]
            if not keep:
                continue
            losses = model([to_tensor(s.image(), device)], [_target(masks[keep], [s.parts[i] for i in keep], device)])
            total += float(sum(losses.values()))
    model.eval()
    return total / max(len(samples), 1)


def _pretrained(cfg: TrainConfig) -> str | None:
    """The pretrained backbone weights ``cfg.pretrained`` names (``auto``: the locally found ones; none)."""
    if cfg.pretrained == "auto":
        found = local_pretrained_weights(cfg.arch)
        return str(found) if found else None
    if cfg.pretrained in ("", "none"):
        return None
    if not Path(cfg.pretrained).is_file():
        raise SegmentationError(f"pretrained weights {cfg.pretrained} not found (option --pretrained)")
    return cfg.pretrained


def _train_epoch(model, opt, sched, params, ordered: list, cfg: TrainConfig, rng, device, steps: tuple[int, int, int],
                 hist: dict, done=None) -> int:
    """One epoch over the samples ``ordered`` in batches of ``cfg.batch_size``, augmented, until the last of
    ``steps`` (step, total steps, steps per epoch); appends each step's loss to ``hist``, calls ``done(hist)``
    after each; returns the step reached."""
    import torch

    step, total_steps, steps_per_epoch = steps
    for b in range(steps_per_epoch):
        if step >= total_steps:
            break
        images, targets = [], []
        for s in ordered[b * cfg.batch_size:(b + 1) * cfg.batch_size]:
            img, masks, parts = augment(s.image(), s.masks(), list(s.parts), rng, cfg)
            if not parts:
                continue
            images.append(to_tensor(img, device))
            targets.append(_target(masks, parts, device))
        if not images:
            continue
        losses = model(images, targets)
        loss = sum(losses.values())
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(params, 10.0)
        opt.step()
        sched.step()
        step += 1
        hist["steps"].append(step)
        hist["loss"].append(loss.item())
        if done is not None:
            done(hist)
    return step


def _resumed(ckpt_path: Path, cfg: TrainConfig, log) -> tuple[list[dict], dict[str, Any], int, int, Any]:
    """Where training left off in ``ckpt_path``: (history, best, run, epoch, state); a fresh start without one."""
    import torch

    if not ckpt_path.is_file():
        return [], {"mean_iou": -1.0}, 0, 0, None
    state = torch.load(ckpt_path, map_location="cpu", weights_only=True)
    if state.get("config") != json.loads(json.dumps(asdict(cfg))):
        raise SegmentationError(f"{ckpt_path} was written with another training config; remove it or "
                                "train with the same options")
    start_run, start_epoch = int(state["run"]), int(state["epoch"])
    log(f"resuming run {start_run + 1} at epoch {start_epoch + 1}")
    return json.loads(state["history"]), json.loads(state["best"]), start_run, start_epoch, state


def _optimiser(model, cfg: TrainConfig, total_steps: int):
    """AdamW over the trainable parameters, linear warm-up then cosine decay: (params, optimiser, scheduler)."""
    import torch

    params = [p for p in model.parameters() if p.requires_grad]
    opt = torch.optim.AdamW(params, lr=cfg.lr, weight_decay=cfg.weight_decay)
    warm = min(100, max(1, total_steps // 10))
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda k, warm=warm: min(1.0, (k + 1) / warm) * 0.5
        * (1 + math.cos(math.pi * min(k, total_steps) / total_steps)))
    return params, opt, sched


def _checkpoint(path: Path, cfg: TrainConfig, run: int, epoch: int, history: list[dict], best: dict, **states) -> None:
    """The checkpoint ``resume`` continues from (model, optimiser and scheduler states when given)."""
    import torch

    torch.save({"config": json.loads(json.dumps(asdict(cfg))), "run": run, "epoch": epoch, **states,
                "history": json.dumps(history), "best": json.dumps(best)}, path)


def train_segmenter(coco_json: str | Path, images_dir: str | Path | None, out_dir: str | Path,
                    cfg: TrainConfig = TrainConfig(), resume: bool = False, progress: bool = True,
                    log=print) -> dict[str, Any]:
    """Train ``cfg.runs`` runs, keep the best by validation mean IoU in ``out_dir/segmenter.pt``.

    Also writes ``metrics.json``, ``loss_curves.png`` and ``checkpoint.pt`` (every epoch; ``resume``
    continues from it with the same config).
    """
    import torch

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    device = resolve_device(cfg.device, SegmentationError)
    samples = load_coco(coco_json, images_dir)
    train, val = split(samples, cfg.val_fraction, cfg.seed)
    spec = ModelSpec(arch=cfg.arch, min_size=cfg.min_size, max_size=cfg.max_size)
    pretrained = _pretrained(cfg)
    log(f"{len(train)} training / {len(val)} validation images; {cfg.arch} "
        f"{'from ' + pretrained if pretrained else 'from scratch'}; {cfg.runs} run(s) x {cfg.epochs} epochs on {device}")
    ckpt_path = out / "checkpoint.pt"
    history, best, start_run, start_epoch, state = _resumed(ckpt_path, cfg, log) if resume else \
        ([], {"mean_iou": -1.0}, 0, 0, None)
    steps_per_epoch = math.ceil(len(train) / cfg.batch_size)
    total_steps = cfg.epochs * steps_per_epoch if cfg.max_steps <= 0 else min(cfg.max_steps,
                                                                            cfg.epochs * steps_per_epoch)
    bar = None
    if progress:
        from tqdm import tqdm

        bar = tqdm(total=cfg.runs * total_steps, desc="train-segmenter", unit="step")
        bar.update(start_run * total_steps + min(start_epoch * steps_per_epoch, total_steps))
    t0 = time.perf_counter()
    for run in range(start_run, cfg.runs):
        torch.manual_seed(cfg.seed * 1000 + run)
        model = build_model(spec, pretrained).to(device)
        params, opt, sched = _optimiser(model, cfg, total_steps)
        if run not in {h["run"] for h in history}:
            history.append({"run": run, "steps": [], "loss": [], "val": []})
        hist = next(h for h in history if h["run"] == run)
        epoch0 = 0
        if state is not None and run == start_run and start_epoch > 0:
            model.load_state_dict(state["model"])
            opt.load_state_dict(state["optimizer"])
            sched.load_state_dict(state["scheduler"])
            epoch0 = start_epoch
        step = epoch0 * steps_per_epoch
        for epoch in range(epoch0, cfg.epochs):
            if step >= total_steps:
                break
            rng = np.random.default_rng([cfg.seed, run, epoch])
            order = rng.permutation(len(train))
            model.train()
            def shown(h, run=run, epoch=epoch):
                bar.update(1)
                bar.set_postfix(run=run + 1, epoch=epoch + 1, loss=f"{h['loss'][-1]:.3f}")

            step = _train_epoch(model, opt, sched, params, [train[i] for i in order], cfg, rng, device,
                                (step, total_steps, steps_per_epoch), hist, shown if bar else None)
            last = epoch == cfg.epochs - 1 or step >= total_steps
            if (epoch + 1) % cfg.eval_every == 0 or last:
                metrics = evaluate_model(model, val, device)
                metrics.update(epoch=epoch + 1, step=step, run=run, val_loss=_val_loss(model, val, device))
                hist["val"].append({k: metrics[k] for k in ("epoch", "step", "mean_iou", "val_loss", "ap50")})
                log(f"run {run + 1} epoch {epoch + 1}: validation mean IoU {metrics['mean_iou']:.3f} "
                    f"(min part {metrics['min_part_iou']:.3f}), mask AP50 {metrics['ap50']:.3f}, "
                    f"AP {metrics['ap']:.3f}")
                if metrics["mean_iou"] > best["mean_iou"]:
                    best = {k: v for k, v in metrics.items()}
                    save_model(model, spec, out / "segmenter.pt",
                               {"trained_on": str(coco_json), "train_images": len(train), "val_images": len(val),
                                "validation": best, "config": asdict(cfg)})
            _checkpoint(ckpt_path, cfg, run, epoch + 1, history, best, model=model.state_dict(),
                        optimizer=opt.state_dict(), scheduler=sched.state_dict())
        state = None
        if run + 1 < cfg.runs:  # a resume after this point starts the next run from scratch
            _checkpoint(ckpt_path, cfg, run + 1, 0, history, best)
    if bar:
        bar.close()
    wall = time.perf_counter() - t0
    result = {"model": str(out / "segmenter.pt"), "train_seconds": round(wall, 1), "train_images": len(train),
              "val_images": len(val), "best": best, "config": asdict(cfg)}
    (out / "metrics.json").write_text(json.dumps(result, indent=2))
    plot_history(history, out / "loss_curves.png")
    log(f"best: run {best.get('run', 0) + 1} epoch {best.get('epoch')}, mean IoU {best['mean_iou']:.3f}; "
        f"{wall:.0f} s -> {out / 'segmenter.pt'}")
    return result


