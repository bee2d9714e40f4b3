"""`serve run` of serve/config.yaml with other models, on a free loopback port, in its own
process group: for the tests and the load benchmark (a local Ray cluster lives and dies with it).

    with LocalService({"planner": ..., "actor": ..., "mano_dir": ..., "depth_model": ...}, folder) as client:
        client.forecast(...)
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
from pathlib import Path

import yaml

from serve.client import Client

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _default_sigint() -> None:
    """In the child: SIGINT as Python's default (a shell's background job inherits it ignored),
    so that `serve run` shuts Serve and its cluster down when __exit__ sends it."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


class LocalService:
    def __init__(self, args: dict, folder: Path, name: str = "serve", timeout_s: float = 600.0,
                 env: dict | None = None, address: str = "local"):
        """`args` update the application's args of serve/config.yaml (a dict value is merged);
        `env` is added to the environment of `serve run` (EMPIRE_API_KEY: the client sends it too).
        `address` is the cluster `serve run` deploys to (its RAY_ADDRESS): "local" starts one of
        its own, which lives and dies with it; a running cluster's GCS address deploys there, and
        stopping shuts Serve down on it (`serve run`'s Ctrl-C). The replicas then run in that
        cluster's worker processes, with that cluster's environment, not this `env`."""
        self.folder, self.name, self.timeout_s, self.env = Path(folder), name, timeout_s, dict(env or {})
        self.address = address
        self.port = free_port()
        config = yaml.safe_load((REPO / "serve" / "config.yaml").read_text())
        config["http_options"]["port"] = self.port
        base = config["applications"][0]["args"]
        for key, value in args.items():
            base[key] = {**(base.get(key) or {}), **value} if isinstance(value, dict) else str(value)
        self.config = self.folder / f"{name}.yaml"
        self.config.write_text(yaml.safe_dump(config))
        self.log = self.folder / f"{name}.log"
        self.url = f"http://127.0.0.1:{self.port}"
        self.client = Client(self.url, timeout=120, api_key=self.env.get("EMPIRE_API_KEY", ""))

    def __enter__(self) -> Client:
        self._log = open(self.log, "w")
        env = {k: v for k, v in os.environ.items() if k not in ("EMPIRE_API_KEY", "EMPIRE_API_KEY_FILE")}
        env["RAY_ADDRESS"] = self.address  # "local": its own, never one `ray start` left running here
        env.update(self.env)  # a key only when given
        self.process = subprocess.Popen([str(Path(sys.executable).with_name("serve")), "run", str(self.config)],
                                        cwd=REPO, stdout=self._log, stderr=subprocess.STDOUT,
                                        start_new_session=True, env=env, preexec_fn=_default_sigint)
        try:
            self.client.wait_ready(timeout=self.timeout_s)
        except BaseException:
            self.__exit__(None, None, None)
            raise
        return self.client

    def __exit__(self, *exc) -> None:
        os.killpg(self.process.pid, signal.SIGINT)  # serve run shuts Serve and its cluster down
        try:
            self.process.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(self.process.pid, signal.SIGKILL)
            self.process.wait()
        self._log.close()
