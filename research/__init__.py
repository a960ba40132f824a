"""Research probes, one harness: `python -m research {train,plot,profile} ...` (docs/probes.md)."""
