"""What the service tests share: a collecting log, fast remote settings, a small tracking setup."""
from __future__ import annotations

from coordinator.service.remote import RemoteSettings

# a small, quick tracker whose runs through workers must equal the in-process one
TRACK = dict(model="constrained", particles=24, repeat=2, init="truth", seed=3)
FAST = RemoteSettings(heartbeat_s=0.2, heartbeat_timeout_s=5.0, deadline_s=20.0, wait_workers_s=60.0)


class Log(list):
    """A ``log`` callable that keeps its lines."""

    def __call__(self, line: str) -> None:
        self.append(line)

    def has(self, *parts: str) -> bool:
        return any(all(p in line for p in parts) for line in self)
