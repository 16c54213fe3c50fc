"""Stage ``reconstruct``: decomposed neural fields with per-frame object poses (paper Sec. III-B).

A background field plus one VolSDF per discovered object, composed by summing densities,
trained on the kept frames with the paper's losses (L1 colour, L1 depth, Eikonal, the
depth-weighted sparsity loss) and its stage-wise schedule:
1. the background alone, on rays outside every object mask and every robot mask;
2. the objects alone, on rays inside the object masks, poses fixed;
3. everything jointly, poses included (half the rays inside the object masks, half over the
   image, none inside the robot masks); the poses are frozen for a short last phase.

Default model: multi-resolution dense grids with tiny MLP heads, samples only inside each
object's box in its own frame plus a few around the measured depth; `configs/variants/
paper.yaml` selects the paper's MLPs with positional encoding and 192 uniform samples.

Loss weights are given in the paper's units (its code scales metres by 2.5) and converted:
the depth term is multiplied by ``paper_units_per_metre`` and the sparsity decay w becomes
w * paper_units_per_metre per metre.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline import Stage


@dataclass
class SampleCounts:
    background: int = 32  # stratified over the ray's span through the background box
    near_depth: int = 16  # within +-near_depth_m of the measured depth (RGB-D guided; 0 = off)
    near_depth_m: float = 0.03
    object: int = 32  # stratified over the ray's span through each object's box


@dataclass
class FieldParams:
    encoding: str = "grid"  # "grid" (dense multi-resolution grids + tiny MLP) or "frequency" (the paper's)
    grid_levels: int = 4
    grid_base_resolution: int = 12
    grid_finest_voxel_m: float = 0.002
    grid_max_resolution: int = 128
    grid_features: int = 2
    frequencies: int = 6  # positional-encoding octaves ("frequency")
    hidden: int = 32
    layers: int = 1
    activation: str = "relu"  # "relu" or "softplus" (VolSDF's, beta 100)


@dataclass
class ObjectFieldParams(FieldParams):
    colour_layers: int = 1
    beta_init_m: float = 0.004
    beta_min_m: float = 0.0005
    sphere_radius_fraction: float = 0.5  # initial sphere: this share of the box's smallest half-side
    sphere_centre: list[float] | None = None  # object frame; None = the box centre


@dataclass
class BackgroundFieldParams(FieldParams):
    grid_base_resolution: int = 16
    grid_finest_voxel_m: float = 0.006
    grid_max_resolution: int = 192
    frequencies: int = 10
    density_shift: float = -4.0


@dataclass
class LossWeights:
    colour: float = 1.0
    depth: float = 1.0  # w2, paper units
    eikonal: float = 0.1  # w3
    # mean |Laplacian| of the SDF at the Eikonal points (1 / paper unit, the same central
    # differences; Neuralangelo's curvature loss): smooths the surface below the grid's scale
    # (0 = the paper's, which has none)
    curvature: float = 0.0
    sparsity: float = 2e-5  # w4, for a batch of 1024 rays (scaled to the batch size)
    sparsity_decay: float = 200.0  # w in w_sp = exp(-w max(z_m - z_i, 0)), paper units
    # z_m: "all_frames" = the paper's, each pixel's largest depth over all frames;
    # "support_plane" = that, or where the ray meets the table plane if that is farther
    sparsity_depth: str = "support_plane"
    # True: a sample in front of z_m is weighted by the ray's transmittance there (occluded
    # object insides are not penalised); False: the paper's, every sample alike
    sparsity_visible_only: bool = True
    # samples up to this far (m) behind z_m are not penalised: an object's unobserved bottom
    # on the table (0 = the paper's; at 0 the loss lifted the bottoms by 1.5-3.5 cm)
    sparsity_behind_band_m: float = 0.02
    # each sample's term is weighted by its interval over this spacing (m): the paper's 192
    # uniform samples over 3 paper units (1.2 m) are 6.25 mm apart, ours inside an object's box
    # 2-3 mm, so an unweighted sum was 2-3x the paper's loss per unit length (0 = unweighted)
    sparsity_sample_spacing_m: float = 0.00625
    pose_smoothness: float = 0.005  # L1 between consecutive frames' pose corrections
    # a Gaussian prior on each rest segment's pose relative to the first frame's: the squared
    # rotation (rad^2) and translation (m^2) of its shared twist from frame 0's, summed over the
    # rests, times these weights (0 = the paper's, none). pose_init registers each rest by ICP
    # on its depth averaged over up to 30 frames, so a resting pose is measured, not only
    # tracked, and more finely than the images pin it: started from the true poses, the joint
    # phase moves the box's rests 0.09 deg off (bench/oracle_init.py). Seed 0 without the
    # prior, the rests lost to init (box 0.030 -> 0.087 deg, cat 0.095 -> 0.148 deg, duck
    # 0.003 -> 0.012 cm); at 100 / 1000 they stay within 0.01 deg and 0.01 cm of init while
    # the moving frames still improve (at f2344cc, 10 -> 13 of the 15 pose figures better than
    # init on seed 0, 13 -> 14 on seed 1; 1000 / 10000: 11 and 14)
    rest_rotation_prior: float = 100.0  # per rad^2
    rest_translation_prior: float = 1000.0  # per m^2
    # |SDF| at the measured surface points inside each object's mask, truncated at
    # surface_truncation_m (paper units like the depth term; 0 = the paper's, which has none):
    # a direct geometric pull of every frame's pose onto the shared shape. On alone it bent the
    # box's unseen far corner in (F 0.949 -> 0.910); with solid_core it is the default
    surface: float = 1.0
    surface_truncation_m: float = 0.01
    # mean max(d, 0) (paper units) of each SDF at the uniform Eikonal points that fall in the
    # object's carved solid core (stages.neural.space_carving, SolidCoreParams): the unseen inside of
    # an object, below its measured surface, never seen empty, stays solid (0 = the paper's).
    # Without it the box's far bottom corner, which no frame sees, stayed cut 2-3 cm deep
    solid_core: float = 1.0
    paper_units_per_metre: float = 2.5


@dataclass
class Schedule:
    background_iterations: int = 300
    object_iterations: int = 300
    joint_iterations: int = 1200
    freeze_poses_last: float = 0.1  # share of the joint iterations at the end with poses fixed
    # share of the joint iterations at the start with poses fixed (0 = none, the paper's): the
    # fields settle on the initial poses, with the joint phase's rays, before the poses move.
    # Started from the true poses (bench/oracle_init.py), poses that moved against a shape only
    # partly learned drifted off and the shape followed them (the seed-0 duck's rests 0.8-2.1 mm,
    # the box's 0.1-0.27 deg). At 0.3, from pose_init: seed 0 box rotation mean 0.194 -> 0.093 deg,
    # duck translation mean 0.060 -> 0.046 cm, cat rotation mean 0.975 -> 1.108 deg; seed 1 duck
    # 1.217 -> 1.085 deg, cat 0.866 -> 0.795 deg
    freeze_poses_first: float = 0.3
    # "anchor": the objects phase learns each object from the frames that share frame 0's pose
    # only (its pose there is exact), so later frames register to that shape instead of
    # baking their initial pose errors into it; "all": every frame (the paper's)
    object_phase_frames: str = "all"
    # share of the joint iterations at the start in which the object fields are held and only
    # the poses (and the background) move
    joint_pose_warmup: float = 0.0
    # an object whose first pose (frame 0's twist) is shared by fewer than this share of the
    # kept frames is centred on the mean of its twists instead of holding frame 0's pose
    # (reconstruction.pose_gauges; 0 = always hold frame 0's, the paper's and the default).
    # At 0.1 it was the default while the frames before an object's first motion were
    # labelled from a mask the push had already moved (the box's 13 first frames had IoU
    # 0.30): centred, the box's later poses lost a 1 mm offset. With those labels right, its
    # first rest turned 0.3-0.5 deg against the later ones instead (rotation mean 0.47 deg,
    # held 0.19), and the seed-1 duck's, centred, 1.53 deg (held 1.22)
    first_pose_min_share: float = 0.0
    lr_grid: float = 0.02  # grid features
    lr_network: float = 0.002  # MLP weights and beta
    # translation part of the twists, m per step. 1e-4: with every object in view (the
    # keep-in-view poke rule) the initial translations are within 1-2 mm and faster rates let
    # the joint phase drift from them (seed 0 means box / duck / cat 0.18 / 0.08 / 0.29 cm at
    # 1e-3, 0.13 / 0.07 / 0.19 at 3e-4 before the surface and solid-core terms; with them
    # 0.113 / 0.078 / 0.053 at 3e-4, 0.104 / 0.060 / 0.053 at 1e-4; the init's 0.10 / 0.04 /
    # 0.05). 5e-3 was unstable
    lr_poses: float = 0.0001
    # rotation part, rad per step. 3e-4: over seeds 0-2 of the default scene the rotation means
    # fell from 1.33 / 1.33 / 0.84 deg (box / duck / cat) at 1e-3 to 1.17 / 1.20 / 0.61, the
    # duck's and the cat's maxima rose from 5.9 / 4.2 to 6.2 / 5.0 (the init's: 6.5 / 5.7)
    lr_pose_rotation: float = 0.0003
    lr_decay: float = 0.1  # each phase's learning rates decay exponentially to this share
    # > 0: a wall-clock budget for the whole training, shared among the phases in proportion
    # to their iterations (bench/recon_speed.py); the result then depends on the machine
    max_train_s: float = 0.0


@dataclass
class SolidCoreParams:
    """The carving of each object's solid core from the initial poses (stages.neural.space_carving),
    used only when ``losses.solid_core`` > 0."""
    voxel_m: float = 0.004
    free_margin_m: float = 0.005  # a voxel this far in front of a measured depth was seen empty
    min_free_views: int = 2  # frames that must see a voxel empty to carve it
    margin_m: float = 0.006  # the core keeps this far inside the hull, below the measured top, above the table


@dataclass
class ReconstructParams:
    seed: int = 0
    device: str = "auto"  # "auto" (CUDA when there is one), "cpu" or "cuda"
    threads: int = 0  # torch CPU threads, 0 = torch's default
    rays_per_batch: int = 1024
    frames_per_batch: int = 32  # a batch's rays come from this many frames (0 = any frame)
    share_static_poses: bool = True  # a frame where an object has no mask reuses the previous frame's pose twist
    # label an object at rest (no flow mask) with its last mask from when it moved, so that
    # the background never learns it and the object's rays come from every frame
    rest_masks: bool = True
    rest_mask_depth_tol_m: float = 0.02
    # "warped": a rest frame's mask is the fullest of the rest_mask_window nearest masked frames
    # after dropping its pixels outside the object's box, carried over by the initial poses;
    # "nearest": the nearest masked frame's mask copied as it is
    # (warped: the training labels' IoU with the true masks over all kept frames rose from
    # 0.45 / 0.37 / 0.66 to 0.87 / 0.85 / 0.82 (box / duck / cat), but the box's pose error grew
    # 4.95 -> 5.66 deg: the default stays "nearest")
    rest_mask_source: str = "nearest"
    rest_mask_window: int = 8
    # carry a mask touching the image border into rest frames (False: the object, resting
    # partly out of view, gets no rest masks there; on the default scene the box's one cut view
    # would fill 260 rest frames, three quarters of its rays, at an unregistered pose)
    rest_mask_from_border: bool = False
    # complete each carried rest mask with the above-table regions of its frame that it covers
    # by this share (0 = off: the carried pixels only). The last moving frame's mask misses what
    # the pusher hid then; at rest the pusher has left
    rest_mask_completion_overlap: float = 0.1
    rest_mask_min_height_m: float = 0.006  # the above-table band, as masks.min/max_height_m
    rest_mask_max_height_m: float = 0.35
    rest_mask_robot_margin_px: int = 6  # nothing is added this near the robot mask
    sampling: str = "foreground"  # joint phase: "foreground" (the paper's) or "uniform"
    object_fraction: float = 0.5
    eikonal_points: int = 1024  # per object per iteration, half at ray samples, half uniform in the box
    samples: SampleCounts = field(default_factory=SampleCounts)
    object_field: ObjectFieldParams = field(default_factory=ObjectFieldParams)
    background_field: BackgroundFieldParams = field(default_factory=BackgroundFieldParams)
    losses: LossWeights = field(default_factory=LossWeights)
    solid_core_carving: SolidCoreParams = field(default_factory=SolidCoreParams)
    schedule: Schedule = field(default_factory=Schedule)
    box_margin_m: float = 0.02  # around the object's points, in its frame
    mask_frame_stride: int = 4  # render masks for every n-th kept frame (the IoU is over those)
    mask_samples: int = 48
    # beta (m) the masks are rendered with: the surface's silhouette. 0 = the learned beta (the
    # paper's rule), whose Laplace tail adds a rim of ~1 beta around every object
    mask_beta_m: float = 0.0005
    preview_frames: int = 3  # 0 = none


def run(ctx) -> None:
    import json
    import resource
    import time

    import numpy as np
    import torch

    from stages.neural import training as R
    from stages.tracking.pose_tracks import write_pose_tracks
    from stages.recording.mcap_io import Recording

    p: ReconstructParams = ctx.params.reconstruct
    torch.manual_seed(p.seed)
    if p.threads > 0:
        torch.set_num_threads(p.threads)
    device = R.pick_device(p.device)
    rec = Recording(ctx.inputs["recording"])
    kept = json.loads(ctx.inputs["frames"].read_text())["kept"]
    init = json.loads((ctx.inputs["poses"] / "poses.json").read_text())["objects"]
    if not init:
        raise ValueError(f"{ctx.inputs['poses']}: no object pose tracks: nothing to reconstruct")
    plane = json.loads((ctx.inputs["proposals"] / "plane.json").read_text())
    data = R.load_training_data(rec, kept, ctx.inputs["masks"], ctx.inputs["robot_masks"], ctx.progress,
                                (np.asarray(plane["normal"]), float(plane["offset"])))
    object_ids = sorted(int(k) for k in init)
    T_init = np.stack([[np.array(init[str(k)][t]["T_world_object"]) for t in kept] for k in object_ids])
    boxes = {k: R.object_box(data, k, T_init[i], p.box_margin_m) for i, k in enumerate(object_ids)}
    bg_box = R.background_box(data)
    ctx.log.info("background box %s; object boxes %s", bg_box, boxes)
    twists = R.static_twist_index(data.labels, object_ids) if p.share_static_poses else None
    if p.rest_mask_source not in ("warped", "nearest"):
        raise ValueError(f"reconstruct.rest_mask_source must be 'warped' or 'nearest', got {p.rest_mask_source!r}")
    if p.rest_masks:
        geometry = None if p.rest_mask_source == "nearest" else R.MaskGeometry(
            data.K, data.T_world_cam, {k + 1: T_init[i] for i, k in enumerate(object_ids)},
            {k + 1: boxes[k] for k in object_ids})
        regions = None
        if p.rest_mask_completion_overlap > 0:
            regions = R.above_support_regions(data.depth.numpy(), data.dirs.numpy(), data.origin.numpy(),
                                              np.asarray(plane["normal"]), float(plane["offset"]),
                                              p.rest_mask_min_height_m, p.rest_mask_max_height_m)
        data.labels = torch.from_numpy(R.rest_frame_labels(data.labels.numpy(), data.robot.numpy(), data.depth.numpy(),
                                                           p.rest_mask_depth_tol_m, geometry, p.rest_mask_window,
                                                           p.rest_mask_from_border, regions,
                                                           p.rest_mask_completion_overlap, p.rest_mask_robot_margin_px))
    # from here on object i of the scene (in object_ids' order) has label i + 1
    data.labels = R.relabel(data.labels, object_ids)
    twist_index = twists if twists is not None else torch.arange(len(kept)).expand(len(object_ids), -1)
    gauges = R.pose_gauges(twist_index, p.schedule.first_pose_min_share)
    ctx.log.info("first pose shared by %s of %d kept frames; centred on the mean twist: %s",
                 [int((twist_index[i] == 0).sum()) for i in range(len(object_ids))], len(kept),
                 [k for i, k in enumerate(object_ids) if gauges[i]])
    scene = R.build_scene(p, bg_box, [boxes[k] for k in object_ids], torch.as_tensor(T_init), twists,
                          gauges).to(device)
    if p.losses.solid_core > 0:
        scene.solid_cores = R.carve_solid_cores(data, T_init, [boxes[k] for k in object_ids],
                                                (np.asarray(plane["normal"]), float(plane["offset"])),
                                                p.solid_core_carving, ctx.progress)
        ctx.log.info("solid cores (cm^3): %s", {k: round(c.volume_m3 * 1e6, 1) for k, c in zip(object_ids, scene.solid_cores)})
    t0 = time.monotonic()
    history = R.train(scene, data, p, device, ctx.progress, ctx.log)
    train_s = time.monotonic() - t0
    ckpt = ctx.outputs["checkpoints"]
    R.save_scene(scene, ckpt, p, bg_box, {k: boxes[k] for k in object_ids}, object_ids, kept, data.T_world_cam)
    poses = R.refined_poses(scene, kept, len(rec.stamps_ns()))
    write_pose_tracks(ctx.outputs["poses"], {k: list(poses[i]) for i, k in enumerate(object_ids)}, rec.stamps_ns(),
                      "T_world_object, metres; refined by the reconstruction; object frame as in pose_init")
    t1 = time.monotonic()
    R.render_masks(scene, data, object_ids, p, device, ctx.outputs["masks"], ctx.inputs["robot_depth"], ctx.progress)
    R.write_previews(scene, data, p, device, ctx.outputs["previews"])
    R.plot_losses(history, ctx.outputs["previews"] / "losses.png")
    (ctx.outputs["previews"] / "losses.json").write_text(json.dumps(history))
    last = {k: float(np.mean(v[-50:])) for k, v in history.items() if k != "phase"}
    ctx.metrics.update({
        "objects": [str(k) for k in object_ids], "frames": len(kept), "device": str(device),
        "iterations": len(history["total"]), "train_s": round(train_s, 1),
        "render_s": round(time.monotonic() - t1, 1), "final_losses": last,
        "beta_m": {str(k): float(o.beta()) for k, o in zip(object_ids, scene.objects)},
        "peak_rss_gb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20, 2),  # this process
    })


STAGE = Stage(
    name="reconstruct",
    run=run,
    inputs={"recording": "poke.recording", "frames": "frames.frames", "masks": "masks.masks",
            "robot_masks": "robot_masks.masks", "robot_depth": "robot_masks.depth", "poses": "pose_init.poses",
            "proposals": "proposals.proposals"},
    params={"reconstruct": ReconstructParams},
    outputs={"checkpoints": "checkpoints", "poses": "poses", "masks": "masks", "previews": "previews"},
    description="background NeRF + one VolSDF per object with per-frame poses, trained stage-wise",
)
