"""Training SphereVLAD(++): tuple mining, lazy quadruplet loss, sampler, augmentation, trainer, default recipe."""
