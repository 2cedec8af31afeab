"""Training access to datasets: fixed-length windows normalized with the manifest statistics
(`windows`), and the encoded-latent dataset's features and provenance (`latents`)."""
