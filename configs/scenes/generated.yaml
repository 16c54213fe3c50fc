# Scene N of the generated family (stages/sim/scene_generator.py): objects drawn from
# pybullet_data's meshes and primitives, 1-5 movable and 0-2 fixed, the camera, gap, table
# texture and light drawn too.  poke run evaluate -c configs/scenes/generated.yaml -s scene.generator.seed=N
scene:
  generator:
    enabled: true
