"""The reconstruction's params (config key ``reconstruct``): samples per ray, the fields, the
loss weights, the stage-wise schedule and the solid-core carving.

Units: metres, radians, seconds. Loss weights are in the paper's units where it says so (its
code scales metres by ``LossWeights.paper_units_per_metre``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from pipeline.params import choice, non_negative, param, positive, share


@dataclass
class SampleCounts:
    """Samples per ray, by where they lie (``DecomposedScene.render``)."""

    background: int = non_negative(32)  # stratified over the ray's span through the background box
    near_depth: int = non_negative(16)  # within +-near_depth_m of the measured depth (RGB-D guided; 0 = off)
    near_depth_m: float = positive(0.03)  # half-width (m) of the band around the measured depth
    # stratified over the ray's span through each object's box (0: the paper's, background samples only)
    object: int = non_negative(32)


@dataclass
class FieldParams:
    """A field's encoding and MLP head (``stages.neural.fields``)."""

    # "grid": dense multi-resolution feature grids with a tiny MLP (fast on a CPU);
    # "frequency": the paper's positional encoding with a deep MLP
    encoding: str = choice("grid", "grid", "frequency")
    grid_levels: int = positive(4)  # resolutions of the grid, from coarse to fine
    grid_base_resolution: int = positive(12)  # cells along the box's longest side at the coarsest level
    grid_finest_voxel_m: float = positive(0.002)  # cell size (m) aimed at by the finest level
    grid_max_resolution: int = positive(128)  # cap on the finest level's cells along the longest side
    grid_features: int = positive(2)  # features per grid point and level
    frequencies: int = non_negative(6)  # positional-encoding octaves ("frequency")
    hidden: int = positive(32)  # units per hidden layer
    layers: int = non_negative(1)  # hidden layers of the density MLP (0 = linear)
    activation: str = choice("relu", "relu", "softplus")  # "softplus": VolSDF's, beta 100


@dataclass
class ObjectFieldParams(FieldParams):
    """An object's VolSDF: its SDF starts as a sphere (VolSDF's geometric initialisation)."""

    colour_layers: int = non_negative(1)  # hidden layers of the radiance MLP (at least 1 is used)
    beta_init_m: float = positive(0.004)  # the Laplace scale beta (m) of the density at the start
    beta_min_m: float = non_negative(0.0005)  # beta is clamped to at least this (m)
    sphere_radius_fraction: float = param(0.5, gt=0, le=1)  # initial sphere: this share of the box's smallest half-side
    sphere_centre: list[float] | None = param(None)  # object frame (m); None = the box centre


@dataclass
class BackgroundFieldParams(FieldParams):
    """The background NeRF in the world frame: coarser grids over a larger box."""

    grid_base_resolution: int = positive(16)
    grid_finest_voxel_m: float = positive(0.006)
    grid_max_resolution: int = positive(192)
    frequencies: int = non_negative(10)
    # added to the raw density before the softplus: the background starts nearly empty
    density_shift: float = param(-4.0)


@dataclass
class LossWeights:
    """Weights of the loss terms (``stages.neural.losses.training_losses``); 0 turns a term off."""

    colour: float = non_negative(1.0)  # w1, L1 colour
    depth: float = non_negative(1.0)  # w2, L1 depth in paper units
    eikonal: float = non_negative(0.1)  # w3
    # mean |Laplacian| of the SDF at the Eikonal points (1 / paper unit; Neuralangelo's
    # curvature loss): smooths the surface below the grid's scale (0 = the paper's, none)
    curvature: float = non_negative(0.0)
    sparsity: float = non_negative(2e-5)  # w4, for a batch of 1024 rays (scaled to the batch size)
    sparsity_decay: float = non_negative(200.0)  # w in w_sp = exp(-w max(z_m - z_i, 0)), per paper unit
    # z_m: "all_frames" = the paper's, each pixel's largest depth over all frames;
    # "support_plane" = that, or where the ray meets the table plane if that is farther (an
    # object that never leaves a pixel would otherwise be that pixel's background)
    sparsity_depth: str = choice("support_plane", "support_plane", "all_frames")
    # True: a sample in front of z_m is weighted by the ray's transmittance there (occluded
    # object insides are not penalised); False: the paper's, every sample alike
    sparsity_visible_only: bool = True
    # samples up to this far (m) behind z_m are not penalised: an object's unobserved bottom
    # rests there on the table, and nothing in the images holds it (0 = the paper's)
    sparsity_behind_band_m: float = non_negative(0.02)
    # each sample's term is weighted by its interval over this spacing (m), so that the loss
    # per unit length of ray does not depend on how densely the sampler samples; 6.25 mm is
    # the paper's spacing, 192 uniform samples over 3 paper units (0 = unweighted, the paper's)
    sparsity_sample_spacing_m: float = non_negative(0.00625)
    pose_smoothness: float = non_negative(0.005)  # L1 between consecutive frames' pose corrections
    # a Gaussian prior on each rest segment's pose relative to the first frame's: the squared
    # rotation (rad^2) and translation (m^2) of its shared twist from frame 0's, summed over
    # the rests, times these weights (0 = the paper's, none). pose_init registers each rest by
    # ICP on its averaged depth, so a resting pose is measured more finely than the images pin
    # it; the prior keeps the rests there while the moving frames are refined
    rest_rotation_prior: float = non_negative(100.0)  # per rad^2
    rest_translation_prior: float = non_negative(1000.0)  # per m^2
    # |SDF| at the measured surface points inside each object's mask, truncated at
    # surface_truncation_m (paper units like the depth term; 0 = the paper's, none): a direct
    # geometric pull of every frame's pose onto the shared shape
    surface: float = non_negative(1.0)
    surface_truncation_m: float = positive(0.01)
    # mean max(d, 0) (paper units) of each SDF at the uniform Eikonal points that fall in the
    # object's carved solid core (stages.neural.space_carving, SolidCoreParams): the unseen
    # inside of an object, below its measured surface, stays solid (0 = the paper's, none)
    solid_core: float = non_negative(1.0)
    paper_units_per_metre: float = positive(2.5)  # the paper's code scales metres by this


@dataclass
class Schedule:
    """The stage-wise optimisation (``stages.neural.training.train``): background, objects, joint."""

    background_iterations: int = non_negative(300)
    object_iterations: int = non_negative(300)
    joint_iterations: int = non_negative(1200)
    freeze_poses_last: float = share(0.1)  # share of the joint iterations at the end with poses fixed
    # share of the joint iterations at the start with poses fixed (0 = none, the paper's): the
    # fields settle on the initial poses, with the joint phase's rays, before the poses move,
    # so that poses do not drift against a shape only partly learned
    freeze_poses_first: float = share(0.3)
    # "anchor": the objects phase learns each object from the frames that share frame 0's pose
    # only (its pose there is exact), so later frames register to that shape instead of
    # baking their initial pose errors into it; "all": every frame (the paper's)
    object_phase_frames: str = choice("all", "all", "anchor")
    # share of the joint iterations at the start in which the object fields are held and only
    # the poses (and the background) move
    joint_pose_warmup: float = share(0.0)
    # an object whose first pose (frame 0's twist) is shared by fewer than this share of the
    # kept frames is centred on the mean of its twists instead of holding frame 0's pose
    # (stages.neural.scene.pose_gauges; 0 = always hold frame 0's, the paper's)
    first_pose_min_share: float = share(0.0)
    lr_grid: float = positive(0.02)  # Adam step size of the grid features
    lr_network: float = positive(0.002)  # Adam step size of the MLP weights and beta
    # Adam step size (m per step) of the translation part of the twists: small, since the
    # initial translations are within a few millimetres and faster rates let the joint phase
    # drift away from them
    lr_poses: float = non_negative(0.0001)
    # the rotation part (rad per step): a 1 mm step and a 1 mrad step move an object's surface
    # by different amounts, so the rotation has its own rate
    lr_pose_rotation: float = non_negative(0.0003)
    lr_decay: float = param(0.1, gt=0, le=1)  # each phase's learning rates decay exponentially to this share
    # > 0: a wall-clock budget (s) for the whole training, shared among the phases in
    # proportion to their iterations (bench/recon_speed.py); the result then depends on the machine
    max_train_s: float = non_negative(0.0)


@dataclass
class SolidCoreParams:
    """The carving of each object's solid core from the initial poses (stages.neural.space_carving),
    used only when ``losses.solid_core`` > 0."""

    voxel_m: float = positive(0.004)  # edge of the carving's voxels (m)
    free_margin_m: float = non_negative(0.005)  # a voxel this far in front of a measured depth was seen empty
    min_free_views: int = positive(2)  # frames that must see a voxel empty to carve it
    # the core keeps this far (m) inside the hull, below the measured top and above the table
    margin_m: float = non_negative(0.006)


@dataclass
class ReconstructParams:
    """The ``reconstruct`` stage: data and labels, sampling, the model, losses and schedule."""

    seed: int = non_negative(0)  # torch's global seed (field initialisation) and the samplers'
    device: str = choice("auto", "auto", "cpu", "cuda")  # "auto": CUDA when there is one
    # torch CPU threads. Some kernels split their work (and their float sums) by the thread
    # count, so it is fixed and part of the version key: the same key gives the same bytes on
    # machines of one CPU kind. 0 = torch's default, the machine's cores.
    threads: int = non_negative(2)
    rays_per_batch: int = positive(1024)
    frames_per_batch: int = non_negative(32)  # a batch's rays come from this many frames (0 = any frame)
    share_static_poses: bool = True  # a frame where an object has no mask reuses the previous frame's pose twist
    # label an object at rest (no flow mask) with its last mask from when it moved, so that
    # the background never learns it and the object's rays come from every frame
    rest_masks: bool = True
    rest_mask_depth_tol_m: float = non_negative(0.02)  # a carried pixel whose depth differs more is left out
    # "warped": a rest frame's mask is the fullest of the rest_mask_window nearest masked frames
    # after dropping its pixels outside the object's box, carried over by the initial poses
    # (so it depends on them); "nearest": the nearest masked frame's mask copied as it is
    rest_mask_source: str = choice("nearest", "nearest", "warped")
    rest_mask_window: int = positive(8)
    # carry a mask touching the image border into rest frames (False: an object resting partly
    # out of view gets no rest masks there: copies of its one cut view in every rest frame
    # would outweigh the frames that show it whole)
    rest_mask_from_border: bool = False
    # complete each carried rest mask with the above-table regions of its frame that it covers
    # by this share (0 = off: the carried pixels only). The last moving frame's mask misses what
    # the pusher hid then; at rest the pusher has left
    rest_mask_completion_overlap: float = share(0.1)
    rest_mask_min_height_m: float = non_negative(0.006)  # the above-table band (m), as masks.min/max_height_m
    rest_mask_max_height_m: float = positive(0.35)
    rest_mask_robot_margin_px: int = non_negative(6)  # nothing is added this near the robot mask (pixels)
    sampling: str = choice("foreground", "foreground", "uniform")  # the joint phase's rays; "foreground": the paper's
    object_fraction: float = share(0.5)  # share of a foreground batch's rays inside the object masks
    # per object per iteration, half at ray samples, half uniform in the box
    eikonal_points: int = param(1024, ge=2)
    samples: SampleCounts = field(default_factory=SampleCounts)
    object_field: ObjectFieldParams = field(default_factory=ObjectFieldParams)
    background_field: BackgroundFieldParams = field(default_factory=BackgroundFieldParams)
    losses: LossWeights = field(default_factory=LossWeights)
    solid_core_carving: SolidCoreParams = field(default_factory=SolidCoreParams)
    schedule: Schedule = field(default_factory=Schedule)
    box_margin_m: float = non_negative(0.02)  # around the object's points, in its frame (m)
    mask_frame_stride: int = positive(4)  # render masks for every n-th kept frame (the IoU is over those)
    mask_samples: int = positive(48)  # samples per ray in each object's box when rendering the masks
    # beta (m) the masks are rendered with: the surface's silhouette. 0 = the learned beta (the
    # paper's rule), whose Laplace tail adds a rim of about one beta around every object
    mask_beta_m: float = non_negative(0.0005)
    preview_frames: int = non_negative(3)  # 0 = none
