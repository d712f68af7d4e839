"""The fault matrix (vslam_control.faults): every row passes its expectations, lost messages and NaN torques are 0."""

import pytest

from vslam_control.faults import FAULTS, run_fault

RECOVERY_LIMIT_S = {'observer_restart': 8.0, 'landmark_restart': 1.0, 'occlusion': 1.0, 'occlusion_noisy': 3.0, 'torque_saturation': 3.0,
                    'dropouts': 9.0, 'latency': 9.0, 'latency_uncompensated': 9.0}


@pytest.mark.parametrize('fault', FAULTS, ids=[f.name for f in FAULTS])
def test_fault_row(fault, tmp_path):
    r = run_fault(fault, tmp_path)
    assert r['messages_lost'] == 0
    assert r['nonfinite_torques'] == 0
    assert r['time_to_recover_s'] is not None and r['time_to_recover_s'] <= RECOVERY_LIMIT_S[fault.name], r
    assert r['final_position_error_m'] < fault.threshold_m
