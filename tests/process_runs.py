"""Starting and stopping the processes of a multi-process test (jax.distributed on 127.0.0.1)."""

import socket
import subprocess
import sys
from pathlib import Path


class Run:
    """A Python process whose output goes to a file (processes writing to pipes read
    one after the other could block each other at a barrier)."""

    def __init__(self, argv: list, log: Path, env: dict | None = None, cwd: Path | None = None):
        self.log = log
        self._f = open(log, "w")  # noqa: SIM115 - closed in communicate
        self.proc = subprocess.Popen(
            [sys.executable, *map(str, argv)], stdout=self._f, stderr=subprocess.STDOUT, env=env, cwd=cwd
        )
        self.pid = self.proc.pid

    def communicate(self, timeout: float) -> tuple[str]:
        """Waits at most `timeout` seconds (then kills it); (everything it printed,)."""
        try:
            self.proc.wait(timeout=timeout)
        finally:
            if self.proc.poll() is None:
                self.proc.kill()
                self.proc.wait()
            self._f.close()
        return (self.log.read_text(),)

    @property
    def returncode(self):
        return self.proc.returncode

    def wait(self, timeout):
        return self.proc.wait(timeout=timeout)


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def process_flags(port: int, count: int, index: int) -> list[str]:
    """The flags that make a process index `index` of `count` around 127.0.0.1:port."""
    return ["--coordinator", f"127.0.0.1:{port}", "--num-processes", str(count), "--process-id", str(index)]
