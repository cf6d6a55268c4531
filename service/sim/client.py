"""One PyBullet client per process (PyBullet is not thread-safe; clients cannot cross processes)."""
from __future__ import annotations

import os

import pybullet
import pybullet_data
from pybullet_utils import bullet_client

from service.sim import quiet_native_output

_client: bullet_client.BulletClient | None = None
_pid: int | None = None


def get_client() -> bullet_client.BulletClient:
    """The process's DIRECT client, created on first use and again after a fork."""
    global _client, _pid
    if _client is None or _pid != os.getpid():
        with quiet_native_output():
            _client = bullet_client.BulletClient(connection_mode=pybullet.DIRECT)
        _client.setAdditionalSearchPath(pybullet_data.getDataPath())
        _pid = os.getpid()
    return _client
