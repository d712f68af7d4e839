"""The QoS of the pipeline's topics: the topic table's settings (contract/topics.py) as rclpy profiles."""

from __future__ import annotations

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from vslam_control.contract.topics import BY_NAME, Qos


def qos_profile(q: Qos) -> QoSProfile:
    return QoSProfile(
        history=HistoryPolicy.KEEP_LAST, depth=q.depth,
        reliability=ReliabilityPolicy.RELIABLE if q.reliability == 'reliable' else ReliabilityPolicy.BEST_EFFORT,
        durability=(DurabilityPolicy.TRANSIENT_LOCAL if q.durability == 'transient_local'
                    else DurabilityPolicy.VOLATILE))


def topic_qos(name: str) -> QoSProfile:
    return qos_profile(BY_NAME[name].qos)
