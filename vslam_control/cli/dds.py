"""The DDS side of a run: a free ROS_DOMAIN_ID held for it, its Fast DDS profile and the environment of its processes.

Every process of a run (the nodes, and vslam_run with its recorder) gets the same domain, discovery on localhost only
(or across the ``--netns`` link) and a fast-discovery profile, so that runs started at once on one machine never see
each other. The test suite and ``bench/dds_ring.py`` isolate their own graphs with the same pieces.
"""

from __future__ import annotations

import fcntl
import random
import tempfile
from pathlib import Path

from vslam_control.errors import ConfigError

DOMAIN_LOCK_DIR = Path(tempfile.gettempdir()) / 'vslam_control_domains'


def fastdds_profile(own_ip: str | None = None, peers: tuple[str, ...] = ()) -> str:
    """The Fast DDS participant profile of the run: fast discovery announcements.

    With ``own_ip`` (``--netns``) the participant talks UDPv4 on that address only, with no shared-memory
    transport (which would bypass the link between the namespaces), and discovers by unicast to ``peers``.
    """
    transports = link = peer_list = ''
    if own_ip is not None:
        transports = f"""
  <transport_descriptors>
    <transport_descriptor>
      <transport_id>vslam_link</transport_id>
      <type>UDPv4</type>
      <interfaceWhiteList><address>{own_ip}</address></interfaceWhiteList>
    </transport_descriptor>
  </transport_descriptors>"""
        link = """
      <userTransports><transport_id>vslam_link</transport_id></userTransports>
      <useBuiltinTransports>false</useBuiltinTransports>"""
        locators = ''.join(f'<locator><udpv4><address>{a}</address></udpv4></locator>' for a in (own_ip, *peers))
        peer_list = f"""
        <initialPeersList>{locators}</initialPeersList>"""
    return f"""<?xml version="1.0" encoding="UTF-8" ?>
<profiles xmlns="http://www.eprosima.com/XMLSchemas/fastRTPS_Profiles">{transports}
  <participant profile_name="vslam_run" is_default_profile="true">
    <rtps>{link}
      <builtin>{peer_list}
        <discovery_config>
          <initialAnnouncements>
            <count>20</count>
            <period><sec>0</sec><nanosec>100000000</nanosec></period>
          </initialAnnouncements>
          <leaseDuration><sec>3</sec><nanosec>0</nanosec></leaseDuration>
          <leaseAnnouncement><sec>0</sec><nanosec>500000000</nanosec></leaseAnnouncement>
        </discovery_config>
      </builtin>
    </rtps>
  </participant>
</profiles>
"""


def dds_environment(domain: int, profile: Path, across_link: bool = False) -> dict[str, str]:
    """Environment of every process of a run: its own domain, discovery on localhost only by default.

    Across the ``--netns`` link the range must include the link's subnet; the profiles still keep DDS on the link
    addresses, which exist only between the two namespaces.
    """
    return {'ROS_DOMAIN_ID': str(domain), 'ROS_AUTOMATIC_DISCOVERY_RANGE': 'SUBNET' if across_link else 'LOCALHOST',
            'FASTRTPS_DEFAULT_PROFILES_FILE': str(profile)}


class DomainLock:
    """A free ROS_DOMAIN_ID, held with an advisory lock so that concurrent runs never share one."""

    def __init__(self, rng: random.Random | None = None):
        DOMAIN_LOCK_DIR.mkdir(parents=True, exist_ok=True)
        rng = rng or random.SystemRandom()
        candidates = list(range(1, 233))          # 233+ fail in Fast DDS ("port number is too high")
        rng.shuffle(candidates)
        for d in candidates:
            fh = open(DOMAIN_LOCK_DIR / f'{d}.lock', 'w')
            try:
                fcntl.flock(fh, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except OSError:
                fh.close()
                continue
            self.domain, self._fh = d, fh
            return
        raise ConfigError('ROS_DOMAIN_ID', 'no free domain id in 1..232')

    def release(self) -> None:
        self._fh.close()
