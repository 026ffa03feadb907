"""imaginenav_train: Where2Imagine and PointNav models, training loops and checkpoints."""
