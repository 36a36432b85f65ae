"""Training data: logs -> memmapped TensorDict dataset, the stream sampler, BEV augmentation."""
