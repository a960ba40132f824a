"""The DVC pipeline's own logic, by concern: mesh sets, rendering runs, pairs and shards, data formats,
evaluation; ``pipeline.stages`` holds the thin entry points that ``dvc.yaml`` runs."""
