"""One PyBullet client per process (PyBullet is not thread-safe; clients cannot cross processes)."""
from __future__ import annotations

import functools
import os

import pybullet
import pybullet_data
from pybullet_utils import bullet_client

from service.sim import quiet_native_output


class Client(bullet_client.BulletClient):
    """A `BulletClient` that binds each PyBullet function to its client id once. The base class builds a new
    `functools.partial` (and asks `inspect.isbuiltin`) at every attribute access: about 2 us of each of the
    hundreds of thousands of calls a plan makes, 4 % of `auto`'s time (cProfile, v2 `experience`)."""

    def __getattr__(self, name: str):
        attribute = super().__getattr__(name)
        self.__dict__[name] = attribute
        return attribute

    def disconnect(self) -> None:
        """Disconnect, then forget the bound functions: PyBullet gives this id to the next client it connects."""
        pybullet.disconnect(physicsClientId=self._client)
        self._client = -1
        for name in [k for k, v in vars(self).items() if isinstance(v, functools.partial)]:
            del self.__dict__[name]


_client: Client | None = None
_pid: int | None = None


def get_client() -> Client:
    """The process's DIRECT client, created on first use and again after a fork."""
    global _client, _pid
    if _client is None or _pid != os.getpid():
        with quiet_native_output():
            _client = Client(connection_mode=pybullet.DIRECT)
        _client.setAdditionalSearchPath(pybullet_data.getDataPath())
        _pid = os.getpid()
    return _client
