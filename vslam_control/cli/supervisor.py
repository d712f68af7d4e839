"""The node processes of a run: started without a shell, each with its log file, watched, killed, restarted and
stopped (SIGINT first) by :class:`Supervisor`; :func:`transition_reason` reads why a node refused a lifecycle transition
out of its log.
"""

from __future__ import annotations

import signal
import subprocess
import time
from pathlib import Path


class Supervisor:
    """Starts, watches and stops the node processes (no shell)."""

    def __init__(self, names_and_cmds: list[tuple[str, list[str]]], env: dict, log_dir: Path,
                 node_envs: dict[str, dict] | None = None):
        self.procs: dict[str, subprocess.Popen] = {}
        self.logs: dict[str, Path] = {}
        self.cmds = dict(names_and_cmds)
        self.env = env
        self.node_envs = node_envs or {}
        self.restarts: dict[str, int] = {}
        for name, cmd in names_and_cmds:
            self.logs[name] = log_dir / f'{name}.log'
            self._start(name, cmd)

    def _start(self, name: str, cmd: list[str]) -> None:
        self.procs[name] = subprocess.Popen(cmd, env=self.node_envs.get(name, self.env), stdin=subprocess.DEVNULL,
                                            stdout=self.logs[name].open('a'), stderr=subprocess.STDOUT,
                                            start_new_session=True, preexec_fn=_die_with_parent)

    def kill(self, name: str) -> None:
        p = self.procs[name]
        if p.poll() is None:
            p.kill()
            p.wait()

    def restart(self, name: str, extra: list[str]) -> None:
        self.restarts[name] = self.restarts.get(name, 0) + 1
        self._start(name, self.cmds[name] + extra)

    def exited(self) -> dict[str, int]:
        return {n: p.returncode for n, p in self.procs.items() if p.poll() is not None}

    def stop(self, idle, timeout: float = 8.0) -> None:
        """SIGINT, then SIGTERM, then SIGKILL: clean shutdown first. ``idle()`` runs while waiting (the recorder
        keeps recording what the nodes publish on their way out)."""
        for sig, wait in ((signal.SIGINT, timeout), (signal.SIGTERM, 3.0), (signal.SIGKILL, 2.0)):
            alive = [p for p in self.procs.values() if p.poll() is None]
            if not alive:
                return
            for p in alive:
                try:
                    p.send_signal(sig)
                except ProcessLookupError:
                    pass
            deadline = time.monotonic() + wait
            while time.monotonic() < deadline and any(p.poll() is None for p in alive):
                idle()

    def tail(self, name: str, lines: int = 5) -> str:
        try:
            text = self.logs[name].read_text().strip().splitlines()
        except OSError:
            return ''
        return ' | '.join(text[-lines:])


def _die_with_parent() -> None:
    """In the child, before exec: get SIGTERM if vslam_run itself dies (even by SIGKILL), so no node is orphaned."""
    import ctypes

    try:
        ctypes.CDLL('libc.so.6', use_errno=True).prctl(1, signal.SIGTERM)     # PR_SET_PDEATHSIG
    except OSError:
        pass


def transition_reason(log: Path, node: str) -> str:
    """The reason ``node`` logged for a failed transition (PipelineNode.on_configure), or what its log ends with."""
    try:
        lines = log.read_text(errors='replace').splitlines()
    except OSError:
        lines = []
    marker = 'configure failed: '
    for line in reversed(lines):
        if marker in line and f'[{node}]' in line:
            return line.split(marker, 1)[1].strip()
    return ' | '.join(lines[-3:]) or 'no reason in its log'
