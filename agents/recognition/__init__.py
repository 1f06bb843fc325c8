"""Recognition: the imitator's own primitives seen in pixels' poses (features, VQ, HMMs, segmentation, self-observation)."""
