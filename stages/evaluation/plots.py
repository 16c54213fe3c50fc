"""The ``evaluate`` stage's figure: each object's pose errors against the frame index, per
method, with the frames where the object is out of view shaded."""

from __future__ import annotations

from pathlib import Path

_METHODS = {"init": "init (pose_init)", "MF": "MF (TSDF baseline)", "ours": "ours (reconstruct)"}


def out_of_view_spans(kept: list[int], view) -> list[tuple[float, float]]:
    """(first frame - 0.5, last frame + 0.5) of each run of consecutive kept frames whose
    ``view`` (F,) bool is False."""
    spans, start = [], None
    for i, (t, seen) in enumerate(zip(kept, view)):
        if not seen and start is None:
            start = t - 0.5
        if start is not None and (seen or i == len(kept) - 1):
            spans.append((start, (t if not seen else kept[i - 1]) + 0.5))
            start = None
    return spans


def plot_pose_errors(curves: dict, kept: list[int], path: Path) -> None:
    """``path`` (a PNG): per object (rows), rotation (degrees) and translation (centimetres)
    error against the frame index for each method (init = ``pose_init``, MF = the baseline,
    ours = ``reconstruct``), the frames where the object is out of view shaded; ``curves``
    {object: ({method: (rot (F,), trans (F,))}, in view (F,) bool)} over the ``kept`` frames."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not curves:
        return
    fig, axes = plt.subplots(len(curves), 2, figsize=(11, 2.6 * len(curves) + 0.6), squeeze=False)
    for row, (name, (methods, view)) in zip(axes, curves.items()):
        for method, (rot, trans) in methods.items():
            row[0].plot(kept, rot, label=_METHODS.get(method, method), lw=1)
            row[1].plot(kept, trans, label=_METHODS.get(method, method), lw=1)
        for start, stop in out_of_view_spans(kept, view):
            for ax in row:
                ax.axvspan(start, stop, color="0.9", lw=0, zorder=0)
        row[0].set_title(f"{name}: rotation error", fontsize=9)
        row[1].set_title(f"{name}: translation error", fontsize=9)
        row[0].set_ylabel("rotation error (degrees)")
        row[1].set_ylabel("translation error (centimetres)")
        if not all(view):
            row[0].plot([], [], color="0.85", lw=6, label="out of view")
        row[0].legend(fontsize=8)
    for ax in axes[-1]:
        ax.set_xlabel("frame index")
    fig.suptitle("Object pose error against the ground truth per kept frame, relative to the first frame")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
