# The paper-sized memorization: 10,000 synthetic images per object (the paper), PVNet at
# ResNet-18's full width on larger crops, trained much longer: a GPU's job (training picks CUDA
# when torch sees one; estimate_pose.device: cuda for the estimation).
# Layer it on the default: poke run evaluate_memorization -c configs/variants/memorization_paper.yaml
synthesize:
  images_per_object: 10000
  image_size: 256
train_pvnet:
  width: 1.0
  decoder_width: 128
  iterations: 40000
  batch_size: 32
  lr_decay_every: 10000
