"""An exponential moving average of a network's weights over the updates of a run.

A short fine-tuning run on a few hundred labels ends wherever its last batches left it;
the average of its recent weights is a flatter, steadier model (Polyak averaging; the
"EMA" of many detectors' recipes). ``TrainSchedule.weight_average`` is its decay: each
update moves the average ``1 - decay`` of the way to the weights. Floating-point buffers
(BatchNorm's running statistics) are averaged alike; integer ones (its update count) are
the network's own.

The average is a dict of tensors keyed as the network's ``state_dict``, not a module, so
that a DDP run's synchronised BatchNorm (same keys) and the resume file (plain tensors)
need nothing of their own.
"""

from __future__ import annotations

import torch
from torch import nn

RESUME_PREFIX = "average/"


class WeightAverage:
    """The moving average of ``network``'s state."""

    def __init__(self, network: nn.Module, decay: float) -> None:
        if not 0.0 < decay < 1.0:
            raise ValueError(f"a weight average's decay must be in (0, 1), got {decay}")
        self.decay = decay
        self.state = {k: v.detach().clone() for k, v in network.state_dict().items()}

    @torch.no_grad()
    def update(self, network: nn.Module) -> None:
        """One update's step towards ``network``'s current state."""
        for key, value in network.state_dict().items():
            average = self.state[key]
            if average.is_floating_point():
                average.lerp_(value.detach(), 1.0 - self.decay)
            else:
                average.copy_(value)

    def load_into(self, network: nn.Module) -> None:
        """Give ``network`` the averaged state (what the run writes as its weights)."""
        network.load_state_dict(self.state, strict=True)

    def tensors(self) -> dict[str, torch.Tensor]:
        """The state for a resume file, under ``RESUME_PREFIX``."""
        return {f"{RESUME_PREFIX}{k}": v.detach().cpu().contiguous() for k, v in self.state.items()}

    def restore(self, tensors: dict[str, torch.Tensor]) -> None:
        """The state from a resume file's ``tensors`` (all of them, prefixed)."""
        found = {
            k[len(RESUME_PREFIX) :]: v for k, v in tensors.items() if k.startswith(RESUME_PREFIX)
        }
        if found.keys() != self.state.keys():
            raise ValueError("the resume file holds no weight average of this network")
        for key, value in found.items():
            self.state[key].copy_(value)
