"""The grasp planner's params (config key ``grasp_plan``). Units: metres, degrees where named."""

from __future__ import annotations

from dataclasses import dataclass

from pipeline.params import non_negative, param, positive


@dataclass
class GraspPlanParams:
    """``stages.grasping.planner.plan_grasps``: ranked parallel-jaw grasps on one mesh."""

    samples: int = positive(2000)  # surface points tried as a first contact (seeded, uniform over the area)
    seed: int = param(0)
    # Coulomb friction of the pads on the object: the simulator's objects and pads have 0.5;
    # GraspIt!'s rubber-on-plastic default is 1.0, the conservative choice here is lower
    friction: float = positive(0.5)
    # closing lines tried per contact besides its normal: this many azimuths on each of two
    # rings inside its friction cone (0 = along the normal only, which misses tapered bodies)
    cone_rays: int = non_negative(6)
    max_pairs: int = positive(1500)  # antipodal pairs scored at most (evenly thinned): the quality costs ~2 ms each
    cone_edges: int = positive(8)  # edges of each friction cone's polyhedral approximation
    # soft-finger torsional friction (m): moment about the contact normal per newton of normal
    # force, about friction x the pad's contact-patch radius (0.5 x 1 cm)
    torsion_m: float = non_negative(0.005)
    min_width_m: float = positive(0.01)  # narrower contacts are left out: a few mm is a rim, not a body
    # the widest gap between the pads (m): the WSG 50-110's 110 mm; its model's finger joints
    # open to 124 mm, the most a wider stroke can ask of it
    stroke_m: float = param(0.110, gt=0, le=0.124)
    clearance_m: float = non_negative(0.01)  # each pad opens this far beyond its contact before closing
    approach_m: float = positive(0.10)  # the straight final approach, checked against the object all along
    collision_margin_m: float = non_negative(0.002)  # the gripper's hulls grown by this for the checks
    table_clearance_m: float = non_negative(0.005)  # the gripper's lowest point stays this far above the table
    approaches: int = positive(24)  # approach directions tried about each closing axis (evenly spaced)
    # approaches kept: within this of straight down (the paper picks the grasp "orienting
    # downward", clear of the table); 90 allows side grasps
    max_tilt_deg: float = param(30.0, gt=0, le=90)
    collision_points: int = positive(2000)  # surface points of the object the collision checks test
    max_grasps: int = positive(20)  # grasps kept per object, best first
    # two grasps closer than both of these are one: the second is dropped (0 = keep all)
    distinct_m: float = non_negative(0.005)
    distinct_deg: float = non_negative(10.0)
    preview_grasps: int = positive(4)  # the best grasps drawn on each mesh
