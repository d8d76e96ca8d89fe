"""From a checkpoint and a dataset to representations in an export directory."""
