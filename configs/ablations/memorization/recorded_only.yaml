# Memorization ablation: PVNet trained on the recorded frames only (reconstruct's poses and masks).
train_pvnet:
  sources: recorded
