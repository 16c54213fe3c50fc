"""Training PVNet: Adam on cross-entropy of the segmentation plus smooth-L1 of the vectors
inside each object's pixels (PVNet's losses), over augmented crops; weights in safetensors,
the model description in ``model.json``, loss curves as PNG."""

from __future__ import annotations

import json
import logging
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np

from pipeline.params import choice, non_negative, param, positive, share
from stages.memorization.training_data import AugmentParams, Sample


@dataclass
class PVNetParams:
    """The network and its training. The defaults are sized for a 2-core CPU; the paper-sized
    PVNet is ``width: 1.0`` with many more iterations (``configs/variants/memorization_paper.yaml``)."""

    width: float = positive(0.25)  # channel multiplier of ResNet-18 (1.0 = 64..512 channels)
    # decoder channels at strides 4 and 2 (PVNet: 128, 64): with K objects the head reads
    # 2 x 9 x K vector channels from them, so they do not shrink with ``width``
    decoder_width: int = positive(48)
    keypoints: int = positive(8)  # farthest-point keypoints per object, plus the centre (PVNet: 8)
    iterations: int = positive(2000)
    batch_size: int = positive(16)
    learning_rate: float = positive(1e-3)  # Adam (PVNet: 1e-3)
    lr_decay: float = param(0.5, gt=0, le=1)  # the rate is multiplied by this ...
    lr_decay_every: int = positive(800)  # ... every this many iterations
    vote_weight: float = non_negative(1.0)  # weight of the vector loss beside the cross-entropy
    # which images train it: the synthetic set, the recorded frames (reconstruct's poses and
    # rendered masks), or both (the paper)
    sources: str = choice("both", "both", "synthetic", "recorded")
    recorded_share: float = share(0.25)  # with "both": share of each batch from the recorded frames
    recorded_margin: float = positive(1.35)  # crop side / the mask box's longer side, recorded frames
    recorded_min_pixels: int = positive(150)  # smaller rendered masks give no sample
    augment: AugmentParams = field(default_factory=AugmentParams)
    encoder_weights: str = ""  # a local safetensors file of ResNet-18 weights to start from; "" = scratch
    threads: int = non_negative(2)  # torch CPU threads (0 = torch's default); part of the version key
    seed: int = non_negative(0)
    device: str = choice("auto", "auto", "cpu", "cuda")


@dataclass
class TrainingSet:
    """What the network learns: ``classes`` (obj_ids, class c = classes[c - 1]), each object's
    keypoints {obj_id: (P + 1, 3) metres}, and the samples of each source."""

    classes: list[int]
    keypoints_m: dict[int, np.ndarray]
    synthetic: list[Sample]
    recorded: list[Sample]


def _batch(samples: list[Sample], idx: np.ndarray, p: PVNetParams, n_classes: int, stride: int,
           rng: np.random.Generator):
    import torch

    from stages.memorization.training_data import augment, targets

    imgs, labels, vertices = [], [], []
    for i in idx:
        s = augment(samples[int(i)], p.augment, rng)
        label, vertex = targets(s, n_classes, p.keypoints + 1, stride)
        imgs.append(s.rgb)
        labels.append(label)
        vertices.append(vertex)
    image = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float() / 255.0
    return image, torch.from_numpy(np.stack(labels)), torch.from_numpy(np.stack(vertices))


def pvnet_loss(seg, vertex, label, vertex_target, classes: int, keypoints: int, vote_weight: float):
    """(total, cross-entropy, vector loss): PVNet's smooth-L1 on the vectors of each cell's own
    class, averaged over those cells and channels, plus the segmentation's cross-entropy."""
    import torch
    from torch.nn import functional as F

    ce = F.cross_entropy(seg, label)
    onehot = F.one_hot(label, classes + 1)[..., 1:].permute(0, 3, 1, 2).float()  # (B, K, h, w)
    weight = onehot.repeat_interleave(keypoints * 2, dim=1)
    vote = (F.smooth_l1_loss(vertex * weight, vertex_target * weight, reduction="sum")
            / torch.clamp(weight.sum(), min=1.0))
    return ce + vote_weight * vote, ce, vote


def _sample_indices(data: TrainingSet, p: PVNetParams, rng: np.random.Generator) -> tuple[list[Sample], np.ndarray]:
    pool = {"synthetic": data.synthetic, "recorded": data.recorded, "both": data.synthetic + data.recorded}[p.sources]
    if p.sources != "both" or not data.recorded or not data.synthetic:
        return pool, rng.integers(0, len(pool), p.batch_size)
    n_rec = int(round(p.batch_size * p.recorded_share))
    syn = rng.integers(0, len(data.synthetic), p.batch_size - n_rec)
    rec = len(data.synthetic) + rng.integers(0, len(data.recorded), n_rec)
    return pool, np.concatenate([syn, rec])


def train_pvnet(data: TrainingSet, p: PVNetParams, device, progress: Callable[..., Any],
                log: logging.Logger) -> tuple[Any, dict]:
    """Train a PVNet on ``data``; returns (the model, ``history`` {"total", "ce", "vote":
    per-iteration losses, "seconds"}). Raises ValueError when the chosen source has no sample."""
    import torch

    from stages.memorization.pvnet import PVNet, load_encoder_weights

    pool = {"synthetic": data.synthetic, "recorded": data.recorded, "both": data.synthetic + data.recorded}[p.sources]
    if not pool:
        raise ValueError(f"train_pvnet.sources={p.sources!r}: no training sample (synthetic "
                         f"{len(data.synthetic)}, recorded {len(data.recorded)})")
    rng = np.random.default_rng(p.seed)
    model = PVNet(len(data.classes), p.keypoints + 1, p.width, p.decoder_width).to(device)
    if p.encoder_weights:
        log.info("encoder: %d tensors from %s", len(load_encoder_weights(model, Path(p.encoder_weights))),
                 p.encoder_weights)
    opt = torch.optim.Adam(model.parameters(), lr=p.learning_rate)
    sched = torch.optim.lr_scheduler.StepLR(opt, p.lr_decay_every, gamma=p.lr_decay)
    history: dict[str, list[float]] = {"total": [], "ce": [], "vote": []}
    t0 = time.perf_counter()
    model.train()
    for _ in progress(range(p.iterations), desc="train pvnet", unit="it"):
        samples, idx = _sample_indices(data, p, rng)
        image, label, vtarget = (x.to(device) for x in _batch(samples, idx, p, len(data.classes),
                                                               model.OUTPUT_STRIDE, rng))
        seg, vertex = model(image)
        total, ce, vote = pvnet_loss(seg, vertex, label, vtarget, len(data.classes), p.keypoints + 1, p.vote_weight)
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        sched.step()
        for k, v in (("total", total), ("ce", ce), ("vote", vote)):
            history[k].append(float(v.detach()))
    history["seconds"] = time.perf_counter() - t0
    return model.eval(), history


def save_model(model, data: TrainingSet, p: PVNetParams, image_size: int, folder: Path) -> None:
    """``folder/pvnet.safetensors`` (every tensor of the model) and ``folder/model.json``
    (classes, keypoints in each object's frame in metres, width, input size), which
    :func:`load_model` rebuilds the network from."""
    from safetensors.torch import save_file

    folder.mkdir(parents=True, exist_ok=True)
    save_file({k: v.detach().cpu().contiguous() for k, v in model.state_dict().items()},
              str(folder / "pvnet.safetensors"))
    info = {"classes": data.classes, "keypoints_m": {str(k): v.tolist() for k, v in data.keypoints_m.items()},
            "width": p.width, "decoder_width": p.decoder_width, "image_size": image_size,
            "output_stride": model.OUTPUT_STRIDE,
            "class_note": "segmentation class c (1..K) is obj_id classes[c - 1]; 0 = no object"}
    (folder / "model.json").write_text(json.dumps(info, indent=2))


def load_model(folder: Path, device="cpu") -> tuple[Any, dict]:
    """(PVNet in eval mode, the ``model.json`` description) from :func:`save_model`'s folder."""
    from safetensors.torch import load_file

    from stages.memorization.pvnet import PVNet

    folder = Path(folder)
    info = json.loads((folder / "model.json").read_text())
    keypoints = len(next(iter(info["keypoints_m"].values())))
    model = PVNet(len(info["classes"]), keypoints, info["width"], info["decoder_width"])
    model.load_state_dict(load_file(str(folder / "pvnet.safetensors")))
    return model.to(device).eval(), info


def plot_losses(history: dict, path: Path) -> None:
    """Loss curves (total, cross-entropy, vectors; running mean over 25 iterations), log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(7, 4))
    for key in ("total", "ce", "vote"):
        v = np.asarray(history[key])
        k = min(25, len(v))
        ax.plot(np.convolve(v, np.ones(k) / k, mode="valid"), label=key)
    ax.set_yscale("log")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss")
    ax.legend()
    ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
