"""Rendering runs: render units (one object's views), the run over an index, its executors
(a process pool or Ray) and the views' Arrow format."""
