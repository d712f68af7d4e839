"""Flat memory in long realtime runs (issue 25, item 8): what bench/soak.py found growing, each shown in isolation.

No timing, no sleeps: resident memory is read from /proc/self/statm before and after."""

from __future__ import annotations

import mmap
import os

import numpy as np

from vslam_control.ros.buffers import resident_zeros

PAGE = os.sysconf('SC_PAGE_SIZE')


def rss_bytes() -> int:
    with open('/proc/self/statm') as fh:
        return int(fh.read().split()[1]) * PAGE


def test_resident_zeros_is_resident_when_made_so_filling_it_does_not_grow_the_process():
    """The simulator's tick ring: filling an ``np.zeros`` buffer one entry at a time grew the process by the whole
    buffer (its pages are mapped on first write); a ``resident_zeros`` buffer is resident when made and filling it
    adds nothing. 32 MB, so that the allocator's own noise (kB) cannot pass or fail it."""
    n = 4_000_000                              # 32 MB of float64

    def growth_while_filling(buf) -> int:
        before = rss_bytes()
        buf[::PAGE // buf.itemsize] = 1.0      # one write per page, as a ring filled tick by tick does
        return rss_bytes() - before

    # The control: fresh zero pages (what np.zeros gets for a large buffer while glibc's mmap threshold is below it;
    # after a large free glibc raises the threshold, and np.zeros may then get pages that are resident already, so
    # the control maps its own)
    region = mmap.mmap(-1, n * 8)
    lazy = np.frombuffer(region, dtype=float)
    assert growth_while_filling(lazy) > 0.9 * lazy.nbytes     # the growth this fix removes
    del lazy
    region.close()
    ring = resident_zeros(n)
    assert growth_while_filling(ring) < 0.02 * ring.nbytes     # resident when made: filling it costs nothing more
    assert not ring[1:PAGE // 8].any() and ring.dtype == float
    assert resident_zeros(3, dtype=np.int64).dtype == np.int64


def _pose_cdr(T, ns: int, frame: str, v) -> bytes:
    from vslam_control.recording.visualization import serialize

    return serialize(T['geometry_msgs/msg/PoseStamped'](
        header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9, nanosec=ns % 10**9),
                                        frame_id=frame),
        pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=v[0], y=v[1], z=v[2]),
                                         orientation=T['geometry_msgs/msg/Quaternion'](x=v[3], y=v[4], z=v[5],
                                                                                       w=v[6]))),
        'geometry_msgs/msg/PoseStamped')


def test_path_cdr_equals_rosbags():
    """The paths are now written by hand (visualization.path_cdr), byte for byte what rosbags writes."""
    from vslam_control.recording.visualization import path_cdr, serialize, typestore

    T = typestore().types
    rng = np.random.default_rng(5)
    for frame, frames in (('base_link', ()), ('', ('a',)), ('abc', ('', 'base_link', 'x' * 8, 'bc'))):
        poses = [(int(rng.integers(0, 10**12)), f, tuple(float(x) for x in rng.normal(size=7))) for f in frames]
        header = T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=7, nanosec=9), frame_id=frame)
        msg = T['nav_msgs/msg/Path'](header=header, poses=[T['geometry_msgs/msg/PoseStamped'](
            header=T['std_msgs/msg/Header'](stamp=T['builtin_interfaces/msg/Time'](sec=ns // 10**9,
                                                                                  nanosec=ns % 10**9), frame_id=f),
            pose=T['geometry_msgs/msg/Pose'](position=T['geometry_msgs/msg/Point'](x=v[0], y=v[1], z=v[2]),
                                             orientation=T['geometry_msgs/msg/Quaternion'](x=v[3], y=v[4], z=v[5],
                                                                                           w=v[6])))
            for ns, f, v in poses])
        assert path_cdr(7_000_000_009, frame, poses) == serialize(msg, 'nav_msgs/msg/Path')


def test_a_path_keeps_its_newest_poses_in_stamp_order():
    from vslam_control.recording.visualization import _PathState

    path = _PathState(3)
    for ns in (30, 10, 20):
        path.add(ns, 'b', (float(ns),) * 7)
    path.add(5, 'b', (5.0,) * 7)                         # older than every pose kept: not kept
    path.add(40, 'b', (40.0,) * 7)                       # the oldest (10) goes
    assert [ns for ns, _, _ in path.sorted_poses()] == [20, 30, 40] and 10 not in path and 40 in path
    assert path.sorted_poses()[-1] == (40, 'b', (40.0,) * 7) and len(path) == 3


def test_the_recorders_paths_do_not_grow_while_they_fill():
    """vslam_run's recorder kept each path sample as a rosbags PoseStamped (880 bytes of Python objects): its
    three paths of 1000 samples grew it by 2.6 MB as they filled, which in a loaded realtime run (where many
    samples are missing) took the whole of a 300 s soak (+20 MB/h). Now preallocated rows: feeding the samples of
    the full paths (and publishing each path every second, as a run does) allocates next to nothing that stays."""
    import gc
    import tracemalloc

    from vslam_control.recording.visualization import PATH_TOPICS, DerivedTopics, typestore
    from vslam_control.scenario.schema import load_scenario

    T = typestore().types
    derived = DerivedTopics.from_scenario(load_scenario('paper.yaml'))
    n = derived.config.path_max_poses
    step = derived.path_ns
    rng = np.random.default_rng(1)
    msgs = {topic: [_pose_cdr(T, k * step, 'base_link', tuple(rng.normal(size=7))) for k in range(n + 1)]
            for topic in PATH_TOPICS}
    for topic in PATH_TOPICS:                             # the first sample: whatever is built once is built
        derived.feed(topic, msgs[topic][0])
    gc.collect()
    tracemalloc.start()
    try:
        before = tracemalloc.get_traced_memory()[0]
        published = 0
        for k in range(1, n + 1):
            for topic in PATH_TOPICS:
                published += sum(t.startswith('/visualization/path/') for t, _ in derived.feed(topic, msgs[topic][k]))
        gc.collect()
        grown = tracemalloc.get_traced_memory()[0] - before
    finally:
        tracemalloc.stop()
    assert published == 3 * (n // round(derived.publish_ns / step))          # every path once per second
    assert all(len(state) == n for state in derived.paths.values())
    assert grown < 200_000, f'{grown} bytes kept for {3 * n} path samples'  # was 2.6 MB
