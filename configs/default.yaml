# The default scene and pipeline params. Each top-level section is read by the stage(s)
# that declare it (`poke dag` lists them); an unknown key is an error that names its line.

scene:
  seed: 0
  objects:
    - name: duck            # pybullet_data's duck, textured
      shape: mesh
      mesh: duck.obj
      scale: 0.05
      upright_rpy_deg: [90, 0, 0]
      texture: model
      mass_kg: 0.12
    - name: cat             # pybullet_data's teddy stands in for the paper's cat
      shape: mesh
      mesh: teddy2_VHACD_CHs.obj
      scale: 0.1
      upright_rpy_deg: [90, 0, 0]
      texture: procedural
      texture_seed: 11
      mass_kg: 0.12
    - name: box             # a coffee box
      shape: box
      size: [0.15, 0.09, 0.06]
      texture: procedural
      texture_seed: 23
      mass_kg: 0.2
    - name: thermos         # fixed to the table: poking must prune it
      shape: cylinder
      size: [0.07, 0.07, 0.12]
      texture: procedural
      texture_seed: 31
      fixed: true
  depth_noise:
    enabled: true
