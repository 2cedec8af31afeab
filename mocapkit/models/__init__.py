"""Models: the motion VAE (`vae`; its input layout is `kinematics.vae_features`), the latent
mixture prior (`prior`), shared loss helpers (`losses`), encoding datasets into latents
(`encoding`) and continuing clips with the prior (`continuation`)."""
