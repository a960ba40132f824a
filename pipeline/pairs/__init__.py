"""Query/reference pairs: selection, augmentation, packing into Arrow shards, and the training loader."""
