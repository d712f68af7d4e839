"""observer_node: the hybrid VSLAM observer on SLAM_n(3) as a node.

Input: /ee_twist (every control step) and /landmarks (camera steps). Output: /vslam/pose every step,
/vslam/status on camera frames, /vslam/map at a lower rate.

lockstep: step k is processed once its twist and, on camera steps, its landmarks have arrived: correct with the
frame, publish X̂_k, propagate with z_k (the order of the offline loop). realtime: every message is used when it
arrives; a frame that arrives late corrects the current estimate (the latency error is accepted).
"""

from __future__ import annotations

import sys

import numpy as np

from ..errors import ConfigError
from ..simulation import build_observer
from . import messages as m
from .node_common import PipelineNode, StepClock, declare_scenario, run_node, topic_qos
from .topics import OBSERVER_STATUS

# Physically implausible inputs are dropped before they reach the filter state (a 1e300 twist is finite but
# would overflow the state to Inf).
MAX_RATE = 1e3        # rad/s and m/s
MAX_RANGE_M = 1e4
MAP_EVERY_FRAMES = 1      # the map changes only on camera frames: publish it on each (10x below the pose rate)


class ObserverNode(PipelineNode):
    RUNTIME_PARAMETERS = frozenset({'k_o', 'k_map', 'k_anchor', 'k_direction', 'delta_fraction', 'flow_step_target',
                                    'max_substeps'})

    def __init__(self, **kwargs):
        super().__init__('observer_node', **kwargs)
        self.scn, self.mode = declare_scenario(self, 'observer_node')
        self.enable_runtime_parameters('observer_node')
        if self.scn.sections['/**']['directions']:
            raise ConfigError('observer_node.directions', 'known directions need a direction-sensor topic, which '
                              'the ROS pipeline does not have yet; use them offline (vslam_sim)')
        self.observer = build_observer(self.scn, None)
        self.steps = StepClock(self.scn)
        shared = self.scn.sections['/**']
        self.base_frame, self.camera_frame = shared['base_frame'], shared['camera_frame']
        self.twists: dict[int, np.ndarray] = {}
        self.frames: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self.k_next = 0
        self._last_twist: tuple[int, np.ndarray] | None = None
        self.frames_done = 0
        self.t_last_measured: float | None = None
        self.pub_pose = self.counted_publisher(m.msg_class('PoseStamped'), '/vslam/pose')
        self.pub_map = self.counted_publisher(m.msg_class('PointCloud2'), '/vslam/map')
        self.pub_status = self.counted_publisher(m.msg_class('DiagnosticArray'), '/vslam/status')
        self.create_subscription(m.msg_class('TwistStamped'), '/ee_twist', self._on_twist, topic_qos('/ee_twist'))
        self.create_subscription(m.msg_class('PointCloud2'), '/landmarks', self._on_landmarks,
                                 topic_qos('/landmarks'))

    def apply_scenario(self, scn, changed) -> None:
        """New gains, checked like at start-up (positive, discrete stability bound, synergy gap)."""
        from ..simulation import observer_config
        self.observer.reconfigure(observer_config(scn))

    # ------------------------------------------------------------------ inputs
    def _on_twist(self, msg) -> None:
        try:
            z = m.twist_to_array(msg.twist)
        except m.MessageError as exc:
            return self.gate.drop('/ee_twist', 'malformed', str(exc))
        if np.any(np.abs(z) > MAX_RATE):
            return self.gate.drop('/ee_twist', 'implausible', f'|z| > {MAX_RATE:g}')
        ns = self.gate.header('/ee_twist', msg.header, self.camera_frame)
        if ns is None:
            return
        k = self.steps.step(ns)
        if self.k_next == 0 and not self.twists and k > 0:
            self.k_next = k        # (re)started mid-run: begin with the oldest step the history still holds
            self.get_logger().info(f'joining the run at step {k} (t = {k * self.steps.dt:.3f} s)')
        if k < self.k_next:
            return
        if self.mode == 'realtime':
            # The estimate at t_k: the previous twist held since its stamp (exact for a zero-order-hold twist).
            if self._last_twist is not None:
                k_prev, z_prev = self._last_twist
                self.observer.propagate(z_prev, (k - k_prev) * self.steps.dt)
            self._publish_pose(k)
            self._last_twist = (k, z)
            self.k_next = k + 1
            return
        self.twists[k] = z
        self._advance()

    def _on_landmarks(self, msg) -> None:
        try:
            ids, pts = m.point_cloud_to_arrays(msg)
        except m.MessageError as exc:
            return self.gate.drop('/landmarks', 'malformed', str(exc))
        if len(pts) and np.any(np.abs(pts) > MAX_RANGE_M):
            return self.gate.drop('/landmarks', 'implausible', f'a point beyond {MAX_RANGE_M:g} m')
        ns = self.gate.header('/landmarks', msg.header, self.camera_frame)
        if ns is None:
            return
        k = self.steps.step(ns)
        if self.mode == 'realtime':
            if k >= self.k_next - 1:
                self._correct(k, ids, pts)
            return
        if k < self.k_next:
            return
        self.frames[k] = (ids, pts)
        self._advance()

    # ------------------------------------------------------------------ stepping
    def _advance(self) -> None:
        """lockstep: step k once its twist and (camera steps) its frame are in: correct, publish, propagate."""
        while self.k_next in self.twists:
            k = self.k_next
            if self.steps.is_camera_step(k):
                if k not in self.frames:
                    return
                self._correct(k, *self.frames.pop(k))
            self._publish_pose(k)
            self.observer.propagate(self.twists.pop(k), self.steps.dt)
            self.k_next = k + 1

    def _correct(self, k: int, ids: np.ndarray, pts: np.ndarray) -> None:
        t = k * self.steps.dt
        backup = self.observer.snapshot()
        rep = self.observer.correct(t, ids, pts)
        if not self.observer.is_finite():
            self.observer.restore(backup)                # never let a bad frame poison the estimate
            self.gate.drop('/landmarks', 'nonfinite_result')
            return
        n = len(ids)
        if n:
            self.t_last_measured = t
        staleness = float('nan') if self.t_last_measured is None else t - self.t_last_measured
        vals = {'potential': rep.potential, 'potential_before_jump': rep.potential_before_jump,
                'jumped': rep.jumped, 'jumps': self.observer.jumps, 'visible_map': rep.visible_map,
                'visible_anchors': rep.visible_anchors, 'measurements': n,
                'landmarks_in_map': len(self.observer.landmark_ids), 'jump_enabled': rep.jump_enabled,
                'gain_scale': rep.gain_scale, 'substeps': rep.substeps, 'staleness_s': staleness,
                'mode': 'corrected' if n else 'dead_reckoning', 'dropped_messages': self.gate.total,
                'drops': self.gate.summary()}
        ns = self.steps.ns(k)
        self.pub_status.publish(m.make_status(ns, OBSERVER_STATUS, vals, level=0 if n else 1,
                                              message='' if n else 'no landmarks visible: velocity only'))
        self.frames_done += 1
        if self.frames_done % MAP_EVERY_FRAMES == 0 and self.observer.landmark_ids:
            self.pub_map.publish(m.make_point_cloud(ns, self.base_frame, np.array(self.observer.landmark_ids),
                                                    self.observer.map_positions()))

    def _publish_pose(self, k: int) -> None:
        R, p = self.observer.pose
        self.pub_pose.publish(m.make_pose_stamped(self.steps.ns(k), self.base_frame, R, p))


def main(args: list[str] | None = None) -> int:
    return run_node('observer_node', ObserverNode, args)


if __name__ == '__main__':
    sys.exit(main())
