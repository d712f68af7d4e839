"""The rehearsal of a real arm (issue 25): ``vslam_run --config config/rehearsal.yaml --mode realtime``, short.

The simulator behaves like a ros2_control arm (epoch stamps with jitter, no /clock, no /ee_twist, its own joint list,
forward_command), the camera runs at 30 Hz on its own clock 40 ms late; the observer and the controller are configured
as for a real arm. Properties that hold at any speed of the machine: the loop closes on that clock (nothing dropped
for its stamps after the warm-up, the estimate converged, every frame applied at its exposure), and the bag replays.
Tracking numbers under load are bench/rehearsal.py's."""

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

pytestmark = pytest.mark.alone

ROOT = Path(__file__).resolve().parents[1]


def test_the_rehearsal_closes_the_loop_on_the_arms_clock_and_replays():
    sys.path.insert(0, str(ROOT / 'bench'))
    try:
        import rehearsal
    finally:
        sys.path.pop(0)
    r = rehearsal.run('test', duration=7.0)
    assert not r['error'], r['error']
    assert r['time_origin_ns'] > 1_600_000_000 * 10**9                  # the system clock, not a step count
    assert r['time_drops_after_warmup'] == 0, r['drops_after_warmup']
    assert r['converged'] and r['estimate_final_error_m'] < 0.005, r
    # 30 Hz frames over about 6 s after the first twist, each applied at its exposure 40 ms back
    assert r['late_frames_compensated'] >= 150 and r['late_frames_uncompensated'] == 0
    assert r['updates'] >= 3000                                          # 7 s at 500 Hz
    assert np.isfinite(r['tracking_rms_m'])


def test_the_rehearsal_bag_has_what_a_ros2_control_arm_sends(tmp_path):
    """No /clock, no /ee_twist; joint states in the broadcaster's order with a gripper and NaN efforts, stamped on
    the wall clock with jitter; frames stamped 40 ms after a joint state's stamp (the camera's clock)."""
    from rosbags.highlevel import AnyReader

    bag = tmp_path / 'bag'
    proc = subprocess.run([sys.executable, '-m', 'vslam_control.cli.run', '--config',
                           str(ROOT / 'config' / 'rehearsal.yaml'), '--mode', 'realtime', '--duration', '3',
                           '--bag', str(bag), '--no-metrics'], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    counts, js, frames, names, efforts = {}, [], [], set(), []
    with AnyReader([bag]) as reader:
        for c, _, raw in reader.messages():
            counts[c.topic] = counts.get(c.topic, 0) + 1
            if c.topic in ('/joint_states', '/landmarks'):
                msg = reader.deserialize(raw, c.msgtype)
                ns = msg.header.stamp.sec * 10**9 + msg.header.stamp.nanosec
                if c.topic == '/joint_states':
                    js.append(ns)
                    names.add(tuple(msg.name))
                    efforts.append(np.asarray(msg.effort))
                else:
                    frames.append(ns)
    assert '/clock' not in counts and '/ee_twist' not in counts
    (order,) = names
    assert 'gripper_finger_joint' in order and list(order) != sorted(order) and len(order) == 7
    assert all(np.all(np.isnan(e)) for e in efforts)
    periods = np.diff(np.array(js)) * 1e-9
    assert abs(np.median(periods) - 2e-3) < 2e-4 and np.std(periods) > 5e-5    # jittered about 500 Hz
    assert js[0] > 1_600_000_000 * 10**9
    js_set = set(js)
    assert frames and all(f - 40_000_000 in js_set for f in frames)
    assert 25 <= len(frames) / ((js[-1] - js[0]) * 1e-9) <= 35
