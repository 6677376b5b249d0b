"""The fit's state: what a checkpoint holds, shared by the optimiser, the restarts and the RUN folder."""
from __future__ import annotations

from dataclasses import dataclass, field

from fitter.model import InstanceState, MorphableModel
from fitter.multiplex import Multiplex

__all__ = ["FitState"]


@dataclass
class FitState:
    """Everything a checkpoint holds: enough to resume a run bit-for-bit."""

    round: int                                 # rounds completed (0 = only initialised)
    model: MorphableModel
    instances: InstanceState
    multiplex: Multiplex
    history: list[dict] = field(default_factory=list)
    restarts: list[dict] = field(default_factory=list)
    optim: dict = field(default_factory=dict)  # optimiser states
