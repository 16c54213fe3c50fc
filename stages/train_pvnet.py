"""Stage ``train_pvnet``: one multi-object PVNet on the synthetic set and the recorded frames.

The synthetic set's crops (``synthesize``) and crops of the recorded frames around
``reconstruct``'s rendered masks, with its refined poses (the paper trains on both;
``train_pvnet.sources`` picks one for the ablation), augmented as PVNet does. Per object, the
keypoints are 8 farthest-point samples of its reconstructed model plus its centre. Weights in
safetensors, ``model.json`` (classes, keypoints), the loss curves as PNG
(``stages.memorization.training``).
"""

from __future__ import annotations

from pipeline import Stage
from stages.memorization.training import PVNetParams


def run(ctx) -> None:
    import json

    from stages.memorization.training import plot_losses, save_model, train_pvnet
    from stages.memorization.training_data import build_training_set
    from stages.neural.determinism import deterministic_torch
    from stages.neural.training import pick_device

    p: PVNetParams = ctx.params.train_pvnet
    data = build_training_set(ctx.inputs["synthetic"], ctx.inputs["recording"], ctx.inputs["masks"],
                              ctx.inputs["poses"] / "poses.json", p, ctx.progress, ctx.log)
    image_size = json.loads((ctx.inputs["synthetic"] / "objects.json").read_text())["image_size"]
    with deterministic_torch(p.threads, p.seed):
        model, history = train_pvnet(data, p, pick_device(p.device), ctx.progress, ctx.log)
    out = ctx.outputs["weights"]
    save_model(model, data, p, image_size, out)
    plot_losses(history, out / "losses.png")
    (out / "losses.json").write_text(json.dumps(history))
    k = max(1, len(history["total"]) // 10)
    ctx.metrics.update({"samples": {"synthetic": len(data.synthetic), "recorded": len(data.recorded)},
                        "loss_first": round(sum(history["total"][:k]) / k, 4),
                        "loss_last": round(sum(history["total"][-k:]) / k, 4),
                        "vote_loss_last": round(sum(history["vote"][-k:]) / k, 5),
                        "train_seconds": round(history["seconds"], 1)})


STAGE = Stage(
    name="train_pvnet",
    run=run,
    inputs={"synthetic": "synthesize.synthetic", "recording": "poke.recording", "masks": "reconstruct.masks",
            "poses": "reconstruct.poses"},
    params={"train_pvnet": PVNetParams},
    outputs={"weights": "weights"},
    description="PVNet (multi-object) on the synthetic set + recorded frames: safetensors weights, loss curves",
)
