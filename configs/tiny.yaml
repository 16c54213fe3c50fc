# A tiny scene for tests and quick checks: one object, two pokes, small images.
# Layer it on the default: poke run poke -c configs/tiny.yaml
scene:
  objects:
    - name: box
      shape: box
      size: [0.12, 0.08, 0.06]
      texture: procedural
      texture_seed: 23
      mass_kg: 0.2
  camera:
    width: 320
    height: 160
    fx: 270.0
    fy: 270.0
    fps: 5.0
  placement:
    region_min: [0.46, -0.08]
    region_max: [0.6, 0.08]
poking:
  iterations: 2
reconstruct:
  rays_per_batch: 512
  eikonal_points: 256
  samples:
    background: 24
    near_depth: 8
    object: 24
  schedule:
    background_iterations: 80
    object_iterations: 80
    joint_iterations: 160
  mask_samples: 32
  mask_frame_stride: 1
  preview_frames: 2
mesh:
  voxel_m: 0.002
  colour_views: 8
test_scenes:
  scenes: 2
  views: 2
  region_min: [0.46, -0.08]
  region_max: [0.6, 0.08]
synthesize:
  images_per_object: 24
  image_size: 64
  background_frames: 4
  preview_images: 4
train_pvnet:
  iterations: 20
  batch_size: 4
