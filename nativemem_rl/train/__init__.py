"""Training: the stage 0/1/2 losses, loss batches, the row sampler, stage building, checkpoints and
resume, the TorchRL Trainer loop, data-parallel ranks, the q̂ token cache and the train config."""
