"""Stage ``poke``: poke every proposal (supplementary Algorithm 1) and record it all.

Proposals are poked in the paper's order (distance to the plane's right-down corner). Each
gets up to N_p pokes; before each, the start/end path is checked against the other
proposals, the table and the arm's reach, and an unsafe poke is logged and skipped. After
each poke the proposal's box is updated by flow-based registration; a proposal that did
not move is negative and is pruned. The camera records at a fixed rate while objects
move, into a ROS 2 MCAP recording: the boundary, nothing downstream reads the simulator.
The simulator's ground truth goes to the separate ``gt`` output (evaluation only).
"""

from __future__ import annotations

from pipeline import Stage
from stages.perception.discovery import ProposalParams
from stages.poking.policy import PokingParams
from stages.sim.world import SceneParams


def run(ctx) -> None:
    from stages.poking.session import run_poking

    metrics = run_poking(
        world_dir=ctx.inputs["world"], proposals_dir=ctx.inputs["proposals"], scene=ctx.params.scene,
        proposal_params=ctx.params.proposals, poking=ctx.params.poking, recording_path=ctx.outputs["recording"],
        gt_dir=ctx.outputs["gt"], preview_path=ctx.outputs["preview"], log_path=ctx.outputs["log"],
        previews_dir=ctx.workdir / "pokes", progress=ctx.progress, log=ctx.log,
    )
    ctx.metrics.update(metrics)


STAGE = Stage(
    name="poke",
    run=run,
    inputs={"world": "scene.world", "proposals": "proposals.proposals"},
    params={"scene": SceneParams, "proposals": ProposalParams, "poking": PokingParams},
    outputs={"recording": "recording.mcap", "log": "poke_log.json", "gt": "gt", "preview": "preview.png"},
    description="poke the proposals, prune the immovable ones, record the ROS 2 MCAP (+ sim ground truth)",
)
