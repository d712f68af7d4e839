"""``vslam_run --isolate``: the whole run in a network namespace of its own, with a /dev/shm of its own.

A ROS_DOMAIN_ID keeps concurrent runs apart, but anybody on the machine can join a domain (vslam_run prints it) and
publish into the pipeline, and the wheels' Fast DDS has no DDS Security. An isolated run cannot be reached at all:

* **network namespace**: vslam_run (which hosts the recorder) and every node it starts live in a new network
  namespace whose only interface is ``lo``, brought up here. Nothing outside the run can discover or reach its
  participants over UDP, and the run cannot reach the outside either.
* **mount namespace with a private tmpfs on /dev/shm**: Fast DDS's shared-memory transport (its segments, port
  files and locks are files in /dev/shm) would otherwise cross the network namespace. The run keeps the transport,
  and with it its speed, but on a tmpfs nobody else sees. Mount propagation is made private first, so the mount
  never shows up outside. /tmp is not touched: the domain lock files of concurrent runs stay shared.

The namespaces are entered in-process, with ``unshare(2)``, before anything else of the run happens (before rclpy is
imported, before any child exists). As root that is ``unshare(CLONE_NEWNET | CLONE_NEWNS)`` in vslam_run itself:
it keeps its pid, its stdout/stderr and its signals, its children inherit the namespaces, and nothing is started
again (no parent has to forward signals or exit codes). Without root a user namespace is needed too
(``CLONE_NEWUSER``, where the kernel allows unprivileged ones; the caller's uid and gid mapped onto themselves, so
files and ``id`` look the same), and the kernel creates one only for a single-threaded process, which vslam_run is
no longer by the time main() runs (numpy's BLAS threads). Then vslam_run executes itself again (``execv``: same pid,
stdio and environment, so the ROS wheels' ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` and ``LD_LIBRARY_PATH`` stay together):
first a small stage that imports only this module, enters the namespaces and executes the original command line
inside them.

Everything is probed first, in a forked child that takes the very same steps: if any step fails the run falls back
to a plain one (default) or stops with one line and exit code 2 (``--isolate``), and the process itself has not
changed. The fallback's warning is printed with vslam_run's start line, so that a run stopped by a configuration
error still prints nothing but that error.

``--netns`` (the two-host rehearsal on a veth pair, managed with ``ip netns``) keeps the machine's network
namespace: a default run with ``--netns`` is not isolated (a note says so), and ``--isolate --netns`` is an error.

``main(argv)`` called from Python (tests do that, to audit every process start in-process) would move the *caller*
into the namespaces for the rest of its life; so there the default is a plain run, silently, and only an explicit
``--isolate`` isolates (and moves the caller).
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import os
import socket
import struct
import sys
from collections.abc import Callable
from pathlib import Path

#: Environment marker: the identity (``net:[inode]``) of the run's private network namespace. A process that has it
#: and is in that namespace (a vslam_run started from inside a run) is isolated already.
MARKER = 'VSLAM_ISOLATED'
#: Test hook: ``1`` takes the unprivileged way (a user namespace) even as root, to exercise it on a root machine.
VIA_USERNS = 'VSLAM_ISOLATE_VIA_USERNS'
#: What the start line says of an isolated run.
TAG = ', isolated (private network namespace, own /dev/shm)'

CLONE_NEWNS = 0x00020000
CLONE_NEWUSER = 0x10000000
CLONE_NEWNET = 0x40000000
MS_NOSUID, MS_NODEV, MS_REC, MS_PRIVATE = 0x2, 0x4, 0x4000, 0x40000
SIOCGIFFLAGS, SIOCSIFFLAGS, IFF_UP = 0x8913, 0x8914, 0x1
SHM = '/dev/shm'


class Unavailable(Exception):
    """Namespaces cannot be created here; the message says why (one line)."""


def net_namespace() -> str:
    """This process's network namespace, ``net:[inode]``."""
    return os.readlink('/proc/self/ns/net')


def inside() -> bool:
    """Whether this process runs in the private namespace of a run (entered here, or inherited from one)."""
    mark = os.environ.get(MARKER)
    try:
        return bool(mark) and mark == net_namespace()
    except OSError:
        return False


def _libc():
    return ctypes.CDLL(None, use_errno=True)


def _call(what: str, ret: int) -> None:
    if ret != 0:
        raise Unavailable(f'{what}: {os.strerror(ctypes.get_errno())}')


def _read(path: str) -> str | None:
    try:
        return Path(path).read_text().strip()
    except OSError:
        return None


def _userns_refusal() -> str | None:
    """Why unprivileged user namespaces cannot be used here (the sysctls that forbid them), or None."""
    if _read('/proc/sys/kernel/unprivileged_userns_clone') == '0':
        return 'kernel.unprivileged_userns_clone = 0'
    if _read('/proc/sys/user/max_user_namespaces') == '0':
        return 'user.max_user_namespaces = 0'
    return None


def _threads() -> int:
    try:
        return len(os.listdir('/proc/self/task'))
    except OSError:
        return 1


def _unshare(libc, threads: int) -> str:
    """Enter new network and mount namespaces; returns how ('root' or 'user namespace'). ``threads``: of the
    process that is to be isolated (the probe runs in a single-threaded fork of it)."""
    if os.environ.get(VIA_USERNS) != '1':
        if libc.unshare(CLONE_NEWNET | CLONE_NEWNS) == 0:
            return 'root'
        err = ctypes.get_errno()
        if err not in (errno.EPERM, errno.EACCES):
            raise Unavailable(f'unshare(CLONE_NEWNET|CLONE_NEWNS): {os.strerror(err)}')
    why = 'unshare(CLONE_NEWNET) not permitted (needs root or unprivileged user namespaces)'
    refusal = _userns_refusal()
    if refusal:
        raise Unavailable(f'{why}: {refusal}')
    if threads > 1:
        raise Unavailable(f'{why}: a user namespace needs a single-threaded process (this one has {threads} '
                          'threads)')
    uid, gid = os.geteuid(), os.getegid()
    if libc.unshare(CLONE_NEWUSER | CLONE_NEWNET | CLONE_NEWNS) != 0:
        raise Unavailable(f'{why}: unshare(CLONE_NEWUSER): {os.strerror(ctypes.get_errno())}')
    try:
        # Map the caller's own ids onto themselves: the only mapping an unprivileged process may write
        # (setgroups must be denied before gid_map).
        Path('/proc/self/setgroups').write_text('deny')
        Path('/proc/self/uid_map').write_text(f'{uid} {uid} 1')
        Path('/proc/self/gid_map').write_text(f'{gid} {gid} 1')
    except OSError as exc:
        raise Unavailable(f'{why}: user namespace uid/gid map: {exc.strerror}') from None
    return 'user namespace'


def _private_shm(libc) -> None:
    """Make every mount private to this namespace (nothing propagates out), then a fresh tmpfs on /dev/shm."""
    _call("mount --make-rprivate /", libc.mount(None, b'/', None, ctypes.c_ulong(MS_REC | MS_PRIVATE), None))
    if not os.path.isdir(SHM):
        raise Unavailable(f'{SHM} is not a directory')
    _call(f'mount -t tmpfs tmpfs {SHM}', libc.mount(b'tmpfs', SHM.encode(), b'tmpfs',
                                                    ctypes.c_ulong(MS_NOSUID | MS_NODEV), b'mode=1777'))


def _loopback_up() -> None:
    """``ip link set lo up`` without iproute2: SIOCSIFFLAGS on a socket of this namespace (the kernel gives lo
    127.0.0.1/8 and ::1 as it comes up)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        try:
            ifr = fcntl.ioctl(s, SIOCGIFFLAGS, struct.pack('16sH22x', b'lo', 0))
            flags = struct.unpack_from('16sH', ifr)[1]
            fcntl.ioctl(s, SIOCSIFFLAGS, struct.pack('16sH22x', b'lo', flags | IFF_UP))
        except OSError as exc:
            raise Unavailable(f'cannot bring lo up in the new network namespace: {exc.strerror}') from exc
    interfaces = sorted(name for _, name in socket.if_nameindex())
    if interfaces != ['lo']:
        raise Unavailable(f'the new network namespace has interfaces {interfaces}, expected only lo')


def _enter(threads: int) -> str:
    libc = _libc()
    how = _unshare(libc, threads)
    _private_shm(libc)
    _loopback_up()
    return how


def probe(threads: int | None = None) -> tuple[str | None, str | None]:
    """``(how, None)`` if a process with ``threads`` threads (default: this one) can enter the namespaces, how being
    'root' or 'user namespace'; else ``(None, why not)`` in one line. Takes every step of :func:`enter` in a forked
    child, so the process itself is left as it was."""
    if not sys.platform.startswith('linux'):
        return None, f'network namespaces are Linux only (this is {sys.platform})'
    threads = _threads() if threads is None else threads
    read_fd, write_fd = os.pipe()
    pid = os.fork()
    if pid == 0:                                               # the child: try, report, never return
        code = 1
        try:
            os.close(read_fd)
            try:
                os.write(write_fd, _enter(threads).encode())
                code = 0
            except Unavailable as exc:
                os.write(write_fd, str(exc).encode()[:4000])
            except BaseException as exc:                       # anything else: report it, exit
                os.write(write_fd, f'{exc.__class__.__name__}: {exc}'.encode()[:4000])
        finally:
            os._exit(code)
    os.close(write_fd)
    with os.fdopen(read_fd, 'rb') as fh:
        message = fh.read().decode(errors='replace').strip()
    _, status = os.waitpid(pid, 0)
    if os.waitstatus_to_exitcode(status) == 0:
        return message, None
    return None, message or f'the namespace probe failed (wait status {status})'


def enter() -> str:
    """Move this process into a private network namespace (lo only, up) and a mount namespace with its own
    /dev/shm; mark the environment. Returns how ('root' or 'user namespace'). Raises Unavailable."""
    how = _enter(_threads())
    os.environ[MARKER] = net_namespace()
    return how


#: The first stage of a re-executed run (user namespaces need a single-threaded process, and vslam_run has threads
#: by the time main() runs: numpy's BLAS pool). It imports nothing but this module, enters the namespaces, then
#: executes the original command line again, inside them (same pid; environment unchanged).
_STAGE_ONE = 'import sys; from vslam_control.cli.isolate import _stage_one; _stage_one(sys.argv[1:])'


def _stage_one(argv: list[str]) -> None:
    try:
        enter()
    except Unavailable as exc:       # the probe took the same steps; the process may be half in: stop here
        print(f'vslam_run: error: --isolate: {exc} (after a successful probe)', file=sys.stderr)
        sys.exit(2)
    sys.stdout.flush()
    os.execv(sys.executable, [sys.executable, *argv])


def _reexec() -> None:
    """Replace this process (same pid, stdio, environment: the ROS wheels' ``_ROS_WHEELS_BOOTSTRAP_COMPLETE`` and
    ``LD_LIBRARY_PATH`` stay together) by the first stage, which runs this command line again inside."""
    sys.stdout.flush()
    sys.stderr.flush()
    os.execv(sys.executable, [sys.executable, '-c', _STAGE_ONE, *sys.orig_argv[1:]])


def run_isolated(args, body: Callable[[str, str | None], int], program: bool = True) -> int:
    """Run ``body(tag, note)`` (vslam_run's run) isolated as ``args.isolate`` asks: True (``--isolate``: isolated or
    a ConfigError), False (``--no-isolate``), None (default: isolated where possible, else a note). ``tag`` goes into
    the run's start line (', isolated (...)'), ``note`` is one line printed just before it (why not isolated): with
    the run it describes, not before configuration errors.
    ``program``: main() is the process's entry point (not a call from Python, see the module docstring)."""
    from vslam_control.errors import ConfigError

    want = getattr(args, 'isolate', None)
    if want is False:
        return body('', None)
    if inside():
        return body(TAG, None)
    if getattr(args, 'netns', False):
        if want:
            raise ConfigError('--isolate', 'cannot be combined with --netns (the two-host rehearsal uses the '
                                           "machine's network namespace; use --no-isolate)")
        return body('', "vslam_run: not isolated: --netns needs the machine's network namespace for its veth "
                        'link (--no-isolate silences this note)')
    if want is None and not program:
        return body('', None)                # a call from Python: never move the caller unasked
    threads = _threads()
    # A program can always start again single-threaded (the re-exec below), so probe as that.
    how, reason = probe(1 if program else threads)
    if how == 'user namespace' and threads > 1:
        _reexec()                            # does not return
    if how is not None:
        try:
            enter()
        except Unavailable as exc:           # the probe took the same steps; the process may be half in
            raise ConfigError('--isolate', f'{exc} (after a successful probe)') from None
        return body(TAG, None)
    if want:
        raise ConfigError('--isolate', reason)
    return body('', f'vslam_run: not isolated: {reason}')
