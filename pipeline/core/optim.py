"""The learning-rate schedule of the LATMOS trainers (the Lightning acceptance stage and the
automata benchmark's loop; the planner writes the same schedule with its own float ordering, to
retrain its documented models bit for bit): optional linear warm-up, then cosine decay to a floor.
Torch-free, so importing it costs nothing."""

from __future__ import annotations

import math

__all__ = ["lr_factor"]


def lr_factor(step: int, total_steps: int, warmup_steps: int = 0, floor: float = 0.05) -> float:
    """Multiplier of the peak learning rate at optimiser ``step`` (for ``torch.optim.lr_scheduler.LambdaLR``).

    Linear warm-up over ``warmup_steps`` steps, then cosine decay from 1 to ``floor`` at
    ``total_steps``; constant at ``floor`` afterwards.
    """
    if step < warmup_steps:
        return (step + 1) / warmup_steps
    frac = min(1.0, (step - warmup_steps) / max(1, total_steps - warmup_steps))
    return floor + (1.0 - floor) * 0.5 * (1 + math.cos(math.pi * frac))
