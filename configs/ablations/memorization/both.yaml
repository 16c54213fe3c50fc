# Memorization ablation: both sources (the paper, and the default).
train_pvnet:
  sources: both
