"""Pictures of a reconstruction: observed against rendered frames, and the loss curves."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from stages.neural.data import TrainingData
from stages.neural.renderers import render_rays_chunked

_PHASE_COLOURS = {"background": "C0", "objects": "C1", "joint": "C2"}


def write_previews(scene, data: TrainingData, p, device, out: Path, step: int = 2) -> None:
    """``frame_NNNNNN.png`` for ``p.preview_frames`` kept frames evenly picked: the observed and
    the rendered colour (top) and depth (bottom, metres, one colour scale for both), every
    ``step``-th pixel of each, titled with the recording's frame index."""
    from matplotlib import colormaps

    out.mkdir(parents=True, exist_ok=True)
    w, h = data.size
    vv, uu = np.mgrid[0:h:step, 0:w:step]
    shape = vv.shape
    vv, uu = vv.reshape(-1), uu.reshape(-1)
    if p.preview_frames <= 0:
        return
    picks = np.linspace(0, len(data.kept) - 1, p.preview_frames).round().astype(int)
    cmap = colormaps["turbo"]
    scene.update_occupancy()
    for i in sorted(set(picks.tolist())):
        dirs = data.dirs[vv, uu].to(device)
        depth_obs = data.depth[i][vv, uu]
        o = render_rays_chunked(scene, data.origin.to(device).expand(len(dirs), 3), dirs,
                                torch.full((len(dirs),), i, dtype=torch.long, device=device), p.samples,
                                depth_hint=depth_obs.to(device), chunk=16384)
        rgb = (o["rgb"].clamp(0, 1).cpu().numpy().reshape(*shape, 3) * 255).astype(np.uint8)
        obs = data.rgb[i][vv, uu].numpy().reshape(*shape, 3)
        lo, hi = np.percentile(data.z_max.numpy()[data.z_max.numpy() > 0], [1, 99])

        def colour(d):
            img = (cmap(np.clip((d - lo) / max(hi - lo, 1e-6), 0, 1))[..., :3] * 255).astype(np.uint8)
            img[d <= 0] = 0
            return img

        d_obs = colour(depth_obs.numpy().reshape(shape))
        d_ren = colour(o["depth"].cpu().numpy().reshape(shape))
        save_preview(out / f"frame_{data.kept[i]:06d}.png", data.kept[i], obs, rgb, d_obs, d_ren, (lo, hi), cmap)
    scene.clear_occupancy()


def save_preview(path: Path, frame: int, observed: np.ndarray, rendered: np.ndarray, depth_observed: np.ndarray,
                 depth_rendered: np.ndarray, depth_range_m: tuple[float, float], cmap) -> None:
    """A 2 x 2 figure of (h, w, 3) uint8 images, each panel titled: observed and rendered
    colour, observed and rendered depth (coloured by ``cmap`` over ``depth_range_m``, black =
    no depth), with the depth's colour bar in metres; ``frame`` is the recording's frame index."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize

    h, w = observed.shape[:2]
    dpi = 100
    fig, axes = plt.subplots(2, 2, figsize=(2 * w / dpi + 1.6, 2 * h / dpi + 1.0), dpi=dpi, layout="constrained")
    panels = [[(observed, "observed colour"), (rendered, "rendered colour")],
              [(depth_observed, "observed depth (black: none)"), (depth_rendered, "rendered depth")]]
    for row, pair in zip(axes, panels):
        for ax, (img, title) in zip(row, pair):
            ax.imshow(img, interpolation="nearest")
            ax.set_title(title, fontsize=9)
            ax.set_axis_off()
    fig.suptitle(f"recording frame {frame}: observed (left) and rendered (right)", fontsize=10)
    bar = fig.colorbar(ScalarMappable(Normalize(*depth_range_m), cmap), ax=axes[1, :], shrink=0.9, pad=0.02)
    bar.set_label("depth (m)", fontsize=8)
    bar.ax.tick_params(labelsize=7)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)


def plot_losses(history: dict, path: Path) -> None:
    """Loss curves per term (``history`` {term: [per iteration]}, smoothed, log scale) with the
    training phases shaded: each term unweighted, ``total`` the weighted sum that is minimised."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(9.5, 4.5))
    x = np.arange(len(history["total"]))
    win = 1
    for k in (k for k in history if k != "phase"):  # the loss terms, in the order train records them
        y = np.asarray(history[k], dtype=float)
        if (y > 0).any():
            win = max(1, len(y) // 100)
            ys = np.convolve(y, np.ones(win) / win, mode="same")
            ax.plot(x, np.maximum(ys, 1e-8), label=k, lw=1)
    phases = history["phase"]
    start = 0
    for j in range(1, len(phases) + 1):
        if j == len(phases) or phases[j] != phases[start]:
            ax.axvspan(start, j, alpha=0.08, color=_PHASE_COLOURS[phases[start]])
            ax.text((start + j) / 2, 1.0, phases[start], transform=ax.get_xaxis_transform(), ha="center",
                    va="bottom", fontsize=8)
            start = j
    ax.set_yscale("log")
    ax.set_xlabel("iteration (all phases in order)")
    ax.set_ylabel("loss (unweighted term; total: weighted sum)")
    ax.set_title(f"training losses, running mean over {win} iterations; depth-like terms in paper units", fontsize=9,
                 pad=14)
    ax.legend(fontsize=8, loc="center left", bbox_to_anchor=(1.01, 0.5))
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
