"""The synthetic set's params (config key ``synthesize``): viewpoints, crops, occluders,
backgrounds and colour jitter. Units: metres, degrees where a name says ``_deg``, pixels
where it says ``_px``."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.params import non_negative, param, positive, share


@dataclass
class SynthesizeParams:
    """``stages.memorization.synthetic_set.synthesize``: object-centred crops of each
    reconstructed mesh rendered over random backgrounds, in the BOP layout."""

    seed: int = non_negative(0)  # seeds every draw; the set is the same for the same params
    images_per_object: int = positive(1000)  # images of each object
    image_size: int = positive(96)  # side (px) of the square object-centred crops
    # meshes with more faces are decimated (quadric, colours kept) for rendering; the BOP models
    # keep them all. A crop of image_size px shows no finer detail; rendering time grows with faces
    render_faces: int = positive(20000)
    # viewpoints (the paper: poses over 30 hemispheres of different radii, with in-plane rotation)
    hemispheres: int = positive(30)  # concentric hemispheres, radii evenly spaced over radius_m
    radius_m: list[float] = param(factory=lambda: [0.45, 1.1], gt=0)  # camera to object centre (m)
    elevation_deg: list[float] = param(factory=lambda: [8.0, 85.0], ge=0, lt=90)  # above the table plane
    inplane_deg: list[float] = param(factory=lambda: [-30.0, 30.0], ge=-180, le=180)  # PVNet's rotation range
    # where the object's centre lies in the full camera image, as a share of the image around
    # its centre (0 = on the optical axis): test-time crops come from anywhere in the image,
    # where the perspective shows an object slightly differently than on the axis
    off_axis: float = share(0.6)
    # crop window around the object's projected box: side = margin * the box's longer side,
    # its centre moved by up to crop_offset of the side (the detector's box is never exact)
    crop_margin: list[float] = param(factory=lambda: [1.1, 1.6], ge=1)
    crop_offset: float = share(0.12)
    # occluders: another reconstructed object between the camera and the target
    occluder_probability: float = share(0.3)
    occluder_visible: list[float] = param(factory=lambda: [0.4, 0.9], ge=0, le=1)  # target's aimed visible share
    min_visible: float = share(0.3)  # an occluder leaving less of the target visible is redrawn
    occluder_tries: int = positive(8)  # occluder placements tried before the image goes without one
    # backgrounds: shares of recorded frames (objects inpainted away), procedural textures and
    # images of background_dir (renormalised over the sources there are)
    background_mix: list[float] = param(factory=lambda: [0.5, 0.4, 0.1], ge=0)
    background_dir: str = ""  # folder of jpg / png background images; empty = none
    background_frames: int = positive(40)  # recorded frames (with a rendered mask) prepared as backgrounds
    # window side as a share of the frame's shorter side
    background_window: list[float] = param(factory=lambda: [0.15, 0.8], gt=0, le=1)
    background_dilation_px: int = non_negative(7)  # objects' masks grown by this before inpainting
    # lighting and colour jitter (the vertex colours are the recorded radiance; these vary it)
    shading: float = share(0.25)  # amplitude of a smooth multiplicative shading over the objects
    directional_light_probability: float = share(0.3)  # share of images with a directional light's shading
    light_ambient: list[float] = param(factory=lambda: [0.5, 0.9], ge=0, le=1)  # that light's ambient share
    brightness: float = share(0.2)  # image brightness scaled by 1 +- this
    contrast: float = share(0.2)  # image contrast scaled by 1 +- this
    saturation: float = share(0.2)  # saturation scaled by 1 +- this
    hue_deg: float = param(6.0, ge=0, le=180)  # hue turned by up to +- this (deg)
    noise_std: float = param(2.0, ge=0, le=255)  # Gaussian pixel noise (8-bit grey levels)
    blur_probability: float = share(0.2)  # share of images slightly blurred (a Gaussian of sigma 0.5-1 px)
    preview_images: int = positive(8)  # images of each object in preview.png


_PAIRS = ("radius_m", "elevation_deg", "inplane_deg", "crop_margin", "occluder_visible", "background_window",
          "light_ambient")


def check_lengths(p: SynthesizeParams) -> None:
    """ValueError naming the key when a [low, high] param is not two numbers or
    ``background_mix`` not three."""
    for name in _PAIRS:
        value = getattr(p, name)
        if len(value) != 2:
            raise ValueError(f"synthesize.{name} must be two numbers [low, high], got {value!r}")
    if len(p.background_mix) != 3:
        raise ValueError(f"synthesize.background_mix must be three shares (recorded, procedural, folder), "
                         f"got {p.background_mix!r}")
