"""Receding-horizon execution: the observation history and the queue of actions still to execute.

At every control step the policy pushes the new observation into :class:`ObsHistory` and pops one
action from :class:`ActionQueue`; when the queue is empty it predicts a chunk of ``Tp`` actions
from the last ``To`` observations and queues the first ``Ta`` of them. Right after a reset the
history is edge-padded with the first observation, as the training windows are.
"""

from __future__ import annotations

import torch


class ObsHistory:
    """The last ``horizon`` observations, batched: ``get()`` -> ``(B, horizon, ...)``, oldest first."""

    def __init__(self, horizon: int):
        if horizon < 1:
            raise ValueError(f"history horizon must be >= 1, got {horizon}")
        self.horizon = horizon
        self._buf: torch.Tensor | None = None

    def clear(self) -> None:
        self._buf = None

    def __len__(self) -> int:
        return 0 if self._buf is None else self.horizon

    def push(self, obs: torch.Tensor) -> None:
        obs = obs.detach()
        if self._buf is None or self._buf.shape[0] != obs.shape[0] or self._buf.shape[2:] != obs.shape[1:]:
            self._buf = obs.unsqueeze(1).repeat(1, self.horizon, *([1] * (obs.dim() - 1))).clone()
        else:
            self._buf = torch.cat([self._buf[:, 1:], obs.unsqueeze(1)], dim=1)

    def get(self) -> torch.Tensor:
        if self._buf is None:
            raise RuntimeError("observation history is empty: push an observation first")
        return self._buf


class ActionQueue:
    """Actions of the current chunk still to execute, batched ``(B, n, A)``; ``pop()`` -> ``(B, A)``."""

    def __init__(self):
        self._chunk: torch.Tensor | None = None
        self._next = 0

    def clear(self) -> None:
        self._chunk, self._next = None, 0

    def __len__(self) -> int:
        return 0 if self._chunk is None else self._chunk.shape[1] - self._next

    @property
    def empty(self) -> bool:
        return len(self) == 0

    def push(self, chunk: torch.Tensor) -> None:
        if chunk.dim() != 3 or chunk.shape[1] < 1:
            raise ValueError(f"expected a chunk (B, n >= 1, A), got {tuple(chunk.shape)}")
        if not self.empty:
            raise RuntimeError(f"queue still holds {len(self)} actions")
        self._chunk, self._next = chunk, 0

    def pop(self) -> torch.Tensor:
        if self.empty:
            raise RuntimeError("action queue is empty")
        a = self._chunk[:, self._next]
        self._next += 1
        return a
