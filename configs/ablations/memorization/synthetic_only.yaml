# Memorization ablation: PVNet trained on the synthetic set only.
train_pvnet:
  sources: synthetic
