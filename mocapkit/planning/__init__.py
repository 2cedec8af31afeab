"""Planning with the latent prior: `planner` (App. F), used by `mocapkit plan`."""
