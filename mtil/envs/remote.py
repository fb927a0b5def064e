"""Environments in worker processes, possibly of another Python interpreter (``mtil.envs.env_server``).

``RemoteEnvFactory(factory, kwargs, python)`` is a picklable env factory like the data modules' own, so the
rollout callback and ``python -m mtil evaluate`` use it unchanged: each ``RemoteEnv`` starts
``python env_server.py --factory ... --kwargs ...`` and talks to it over pipes (protocol in ``env_server``).
A worker that dies is reported with its exit status and the end of its stderr (``EnvWorkerDied``); a worker that
does not answer within ``timeout_s`` is killed (``TimeoutError``); neither hangs the trainer.
"""

from __future__ import annotations

import json
import os
import select
import subprocess
import sys
import tempfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import gymnasium as gym
import numpy as np

from mtil.envs import env_server
from mtil.envs.env_server import encode

SERVER = Path(env_server.__file__).resolve()


class EnvWorkerDied(RuntimeError):
    """The worker process exited (or closed its pipe) while the trainer waited for it."""


def build_space(desc: Mapping[str, Any] | None) -> gym.Space | None:
    if desc is None:
        return None
    if desc["type"] == "Box":
        return gym.spaces.Box(np.asarray(desc["low"]), np.asarray(desc["high"]), dtype=np.dtype(desc["dtype"]))
    if desc["type"] == "Dict":
        return gym.spaces.Dict({k: build_space(v) for k, v in desc["spaces"].items()})
    if desc["type"] == "Discrete":
        return gym.spaces.Discrete(desc["n"])
    return None


class _TimedReader:
    """File-like ``read`` on the worker's stdout that waits at most ``timeout_s`` for each piece."""

    def __init__(self, env: RemoteEnv) -> None:
        self.env = env

    def read(self, n: int) -> bytes:
        fd = self.env.proc.stdout.fileno()
        ready, _, _ = select.select([fd], [], [], self.env.timeout_s)
        if not ready:
            self.env.kill()
            raise TimeoutError(f"environment worker {self.env.describe()} did not answer within {self.env.timeout_s} s; killed")
        return os.read(fd, n)


class RemoteEnv(gym.Env):
    """A gymnasium environment whose ``reset``/``step``/``render``/``close`` run in a worker process."""

    def __init__(self, factory: str, kwargs: Mapping[str, Any] | None = None, python: str | None = None,
                 timeout_s: float = 300.0, env: Mapping[str, str] | None = None) -> None:
        self.factory, self.kwargs, self.python, self.timeout_s = factory, dict(kwargs or {}), python or sys.executable, timeout_s
        self._stderr = tempfile.TemporaryFile()
        cmd = [self.python, str(SERVER), "--factory", factory, "--kwargs", json.dumps(self.kwargs)]
        try:
            self.proc = subprocess.Popen(cmd, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr,
                                         env={**os.environ, **(env or {})})
        except OSError as e:
            raise EnvWorkerDied(f"cannot start the environment worker {cmd[0]!r}: {e}") from e
        try:
            hello = self._receive()
        except BaseException:  # a worker that could not make the environment: ended and reaped, not left a zombie
            self.kill()
            self._stderr.close()
            raise
        self.observation_space = build_space(hello.get("observation_space"))
        self.action_space = build_space(hello.get("action_space"))
        self.horizon = hello.get("horizon")
        self.metadata = dict(hello.get("metadata") or {})
        self.render_mode = self.kwargs.get("render_mode")

    def describe(self) -> str:
        return f"{self.factory!r} (pid {self.proc.pid}, {self.python})"

    def _stderr_tail(self, n: int = 2000) -> str:
        self._stderr.seek(0)
        return self._stderr.read().decode(errors="replace")[-n:]

    def _receive(self) -> Any:
        try:
            msg = env_server.decode(_TimedReader(self))  # type: ignore[arg-type]
        except EOFError:
            rc = self.proc.wait(timeout=10)
            raise EnvWorkerDied(f"environment worker {self.describe()} exited with status {rc}; its stderr ends with:\n"
                                f"{self._stderr_tail()}") from None
        if not msg.get("ok"):
            raise RuntimeError(f"environment worker {self.describe()}: {msg.get('error')}\n{msg.get('traceback', '')}")
        return msg.get("value")

    def _send(self, message: dict[str, Any]) -> None:
        try:
            self.proc.stdin.write(encode(message))
            self.proc.stdin.flush()
        except (BrokenPipeError, OSError):
            rc = self.proc.wait(timeout=10)
            raise EnvWorkerDied(f"environment worker {self.describe()} exited with status {rc}; its stderr ends with:\n"
                                f"{self._stderr_tail()}") from None

    def call(self, op: str, **fields: Any) -> Any:
        self._send({"op": op, **fields})
        return self._receive()

    # ------------------------------------------------------------------------------------------ gymnasium
    def reset(self, *, seed: int | None = None, options: dict[str, Any] | None = None) -> tuple[Any, dict[str, Any]]:
        obs, info = self.call("reset", seed=seed, options=options)
        return obs, info

    def step_async(self, action: Any) -> None:
        """Send the action and return; ``step_wait`` collects the result (steps many workers at once)."""
        self._send({"op": "step", "action": np.asarray(action)})

    def step_wait(self) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        obs, reward, terminated, truncated, info = self._receive()
        return obs, float(reward), bool(terminated), bool(truncated), info

    def step(self, action: Any) -> tuple[Any, float, bool, bool, dict[str, Any]]:
        self.step_async(action)
        return self.step_wait()

    def render(self) -> Any:
        return self.call("render")

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
        self.proc.wait(timeout=10)  # reaped even when it had ended on its own

    def close(self) -> None:
        if self.proc.poll() is None:
            try:
                self.call("close")
                self.proc.wait(timeout=30)
            except (EnvWorkerDied, TimeoutError, RuntimeError, subprocess.TimeoutExpired):
                self.kill()
        self._stderr.close()

    def __del__(self) -> None:
        if getattr(self, "proc", None) is not None:  # None: the worker never started
            self.kill()


@dataclass(frozen=True)
class RemoteEnvFactory:
    """Picklable ``(render_mode=None) -> RemoteEnv`` (the env factory interface of the data modules).

    Args:
        factory: ``module:callable`` or ``/path/file.py:callable`` as the worker's interpreter can import it.
        kwargs: JSON-able keyword arguments of the factory.
        python: the worker's interpreter (default: this one).
        timeout_s: longest wait for one reply.
        env: extra environment variables for the worker.
    """

    factory: str
    kwargs: Mapping[str, Any] = field(default_factory=dict)
    python: str | None = None
    timeout_s: float = 300.0
    env: Mapping[str, str] = field(default_factory=dict)

    def __call__(self, render_mode: str | None = None) -> RemoteEnv:
        kwargs = dict(self.kwargs)
        if render_mode is not None:
            kwargs["render_mode"] = render_mode
        return RemoteEnv(self.factory, kwargs, self.python, self.timeout_s, self.env)
