"""High-level policies over a frozen low level's latent space (the paper's §3, §4.3, App. C.4,
C.6): SAC over latents (`sac`), its replay (`replay`), the three ways of using a latent prior
(`integrations`: explore, regularize, options), the tasks (`tasks`: AntMaze, Kitchen, plain
gymnasium Box envs), the configuration and presets (`config`), evaluation (`evaluation`) and
the trainer (`trainer`: `mocapkit train highlevel`)."""
