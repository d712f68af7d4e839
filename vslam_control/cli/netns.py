"""A second "host" on this machine: a network namespace joined to this one by a veth pair (``vslam_run --netns``).

DDS is the distributed layer of the pipeline; this rehearses a two-host deployment (robot side: simulator,
camera, recorder; compute side: observer and controller) without a second machine. Every message between the
sides crosses the veth link: the Fast DDS profiles of both sides use UDPv4 on the link address only, without
shared memory. Needs CAP_NET_ADMIN (root). Commands run without a shell.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from vslam_control.errors import ConfigError


def _ip(*args: str) -> None:
    proc = subprocess.run(['ip', *args], capture_output=True, text=True)
    if proc.returncode != 0:
        msg = (proc.stderr.strip().splitlines() or ['failed'])[-1]
        raise ConfigError('--netns', f"'ip {' '.join(args)}': {msg} (needs root or CAP_NET_ADMIN)")


class VethLink:
    """Namespace ``vslam_<domain>_<pid>`` and a /30 veth link 10.213.<domain>.1 (here) ↔ .2 (there)."""

    def __init__(self, domain: int):
        if shutil.which('ip') is None:
            raise ConfigError('--netns', "needs the 'ip' command (iproute2)")
        self.namespace = f'vslam_{domain}_{os.getpid()}'
        self.host_if, self.remote_if = f'vsl{domain}h', f'vsl{domain}r'
        self.host_ip, self.remote_ip = f'10.213.{domain}.1', f'10.213.{domain}.2'
        self._created: list[str] = []
        try:
            _ip('netns', 'add', self.namespace)
            self._created.append('netns')
            _ip('link', 'add', self.host_if, 'type', 'veth', 'peer', 'name', self.remote_if)
            self._created.append('link')
            _ip('link', 'set', self.remote_if, 'netns', self.namespace)
            _ip('addr', 'add', f'{self.host_ip}/30', 'dev', self.host_if)
            _ip('link', 'set', self.host_if, 'up')
            for args in (('addr', 'add', f'{self.remote_ip}/30', 'dev', self.remote_if),
                         ('link', 'set', self.remote_if, 'up'), ('link', 'set', 'lo', 'up')):
                _ip('netns', 'exec', self.namespace, 'ip', *args)
        except ConfigError:
            self.close()
            raise

    def prefix(self) -> list[str]:
        """Command prefix that runs a program inside the namespace (``ip netns exec`` execs it: same pid)."""
        return ['ip', 'netns', 'exec', self.namespace]

    def counters(self) -> dict[str, int]:
        """Packets and bytes that crossed the link, read on the host side of the veth pair."""
        base = Path('/sys/class/net') / self.host_if / 'statistics'
        out = {}
        for key in ('rx_packets', 'tx_packets', 'rx_bytes', 'tx_bytes'):
            try:
                out[key] = int((base / key).read_text())
            except (OSError, ValueError):
                out[key] = 0
        return out

    def close(self) -> None:
        """Remove the link and the namespace (deleting the namespace removes its end of the veth pair)."""
        if 'link' in self._created:
            subprocess.run(['ip', 'link', 'del', self.host_if], capture_output=True)
        if 'netns' in self._created:
            subprocess.run(['ip', 'netns', 'del', self.namespace], capture_output=True)
        self._created.clear()


def net_namespace_of(pid: int) -> str | None:
    """The network-namespace identity of a process (``net:[inode]``), or None if it is gone."""
    try:
        return os.readlink(f'/proc/{pid}/ns/net')
    except OSError:
        return None
