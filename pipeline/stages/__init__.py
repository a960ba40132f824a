"""Stage entry points: one module per `dvc.yaml` stage (and the workflow's gate and fine-tune),
each a thin `main` over the libraries beside this package."""
