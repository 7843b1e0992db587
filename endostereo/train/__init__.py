"""Training and evaluation of STTR: datasets, augmentation, the training loop, metrics."""
