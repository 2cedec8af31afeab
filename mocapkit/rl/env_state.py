"""The checkpoint state of a batched rollout collector: its environments' state and the
latest observations, as tensors and plain data (loadable with ``weights_only=True``)."""

from __future__ import annotations

import numpy as np
import torch


class EnvStateCheckpoint:
    """For collectors with ``env`` (``get_state()`` / ``set_state(dict)``, an ``rng`` entry
    among numpy arrays) and ``observations`` (numpy): `state_dict` / `load_state_dict`."""

    env: object
    observations: np.ndarray

    def state_dict(self) -> dict:
        env = self.env.get_state()
        arrays = {name: torch.from_numpy(np.asarray(value)) for name, value in env.items()
                  if name != "rng"}
        return {"env": arrays, "env_rng": env["rng"],
                "observations": torch.from_numpy(self.observations.copy())}

    def load_state_dict(self, state: dict) -> None:
        env = {name: value.numpy() for name, value in state["env"].items()}
        env["rng"] = state["env_rng"]
        self.env.set_state(env)
        self.observations = state["observations"].numpy().copy()
