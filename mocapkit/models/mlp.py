"""The project's one MLP with D2RL skip connections (Sinha et al. 2020): every hidden layer after
the first also sees the (optionally LayerNorm-ed) input. Used by the low-level policies and
values (ELU, LayerNorm on the inputs), the offline encoder + BC (ReLU, no LayerNorm) and the
high-level SAC actor and critics."""

from __future__ import annotations

import torch
from torch import Tensor, nn

ACTIVATIONS = {"elu": nn.functional.elu, "relu": torch.relu}


class D2RLMLP(nn.Module):
    """[LayerNorm(x) ->] ``layers`` layers of ``hidden`` units, layer i > 0 fed [h, x], ->
    a linear output of ``output_size``.

    Loads the state dicts of both classes it replaced (the low-level's ``D2RLMLP``, same keys,
    and the offline ``SkipMLP``, whose output layer was ``out``)."""

    def __init__(self, input_size: int, hidden: int, layers: int, output_size: int,
                 activation: str = "elu", input_norm: bool = True):
        super().__init__()
        if activation not in ACTIVATIONS:
            raise ValueError(f"activation must be one of {sorted(ACTIVATIONS)}")
        self.activation = ACTIVATIONS[activation]
        self.input_norm = nn.LayerNorm(input_size) if input_norm else nn.Identity()
        self.hidden = nn.ModuleList(
            [nn.Linear(input_size, hidden)]
            + [nn.Linear(hidden + input_size, hidden) for _ in range(layers - 1)])
        self.output = nn.Linear(hidden, output_size)

    def forward(self, inputs: Tensor) -> Tensor:
        x = self.input_norm(inputs)
        h = self.activation(self.hidden[0](x))
        for layer in self.hidden[1:]:
            h = self.activation(layer(torch.cat([h, x], dim=-1)))
        return self.output(h)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        for suffix in ("weight", "bias"):  # SkipMLP checkpoints (offline BC before the merge)
            old = f"{prefix}out.{suffix}"
            if old in state_dict:
                state_dict[f"{prefix}output.{suffix}"] = state_dict.pop(old)
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)
