"""Dataset layer: the in-memory Episode, the LeRobot v3.0 writer and reader, augmentations and
the dataset statistics of the paper's appendix B. See docs/dataset.md."""
