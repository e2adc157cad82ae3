"""Offline pretraining of the learned parts (``train``), orbax checkpoints (``checkpoint``) and the
export of a trained checkpoint to a bundle (``export``)."""
