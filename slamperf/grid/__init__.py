"""Training grids: expand to a manifest, submit as one SLURM array job, run one task."""
