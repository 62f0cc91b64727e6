"""Output files: the CSV/JSON contract of a solution folder, atomic writes, manifests, plots."""
