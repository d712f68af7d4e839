"""Bringing managed nodes up through their lifecycle services, as nav2_lifecycle_manager does: configure, then
activate, for each node by name (``/<node>/change_state``, lifecycle_msgs/srv/ChangeState).

Non-blocking: :meth:`LifecycleManager.poll` advances every node one stage when its service or its answer is there,
so vslam_run's loop keeps recording and supervising while the nodes come up (a restarted node is brought up the
same way, mid-run). A ChangeState answer carries only ``success``; the reason a node gives for a failed configure
is its own log line ``configure failed: <reason>`` (pipeline_lifecycle.PipelineLifecycle.on_configure), which the
caller reads from the node's log.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from lifecycle_msgs.msg import Transition
from lifecycle_msgs.srv import ChangeState, GetState

#: the transitions of a bring-up, in order: (id, label, the state it starts from, the state it reaches)
BRING_UP = ((Transition.TRANSITION_CONFIGURE, 'configure', 'unconfigured', 'inactive'),
            (Transition.TRANSITION_ACTIVATE, 'activate', 'inactive', 'active'))

#: An unanswered request is followed by a get_state after this long: a service response sent before the server
#: has matched the client's response reader is lost (a DDS discovery race, seen with the parameter services), and
#: a transition is not idempotent (a second configure of a configured node fails), so the state decides.
ANSWER_TIMEOUT_S = 2.0


@dataclass
class _Progress:
    change: object                      # ChangeState client
    get: object                         # GetState client
    stage: int = 0                      # index into BRING_UP
    future: object = None
    asked_state: bool = False           # ``future`` is a get_state
    sent_at: float = 0.0


@dataclass(frozen=True)
class TransitionFailure:
    node: str
    transition: str                     # 'configure' or 'activate'


class LifecycleManager:
    """Drives ``configure`` and ``activate`` of the named nodes through ``node``'s service clients."""

    def __init__(self, node, namespace: str = ''):
        self.node = node
        self.namespace = namespace.rstrip('/')
        self._pending: dict[str, _Progress] = {}
        self._clients: dict[str, object] = {}
        self.active: list[str] = []     # in the order they became active

    def bring_up(self, name: str) -> None:
        """Start (or, after a restart, start again) the bring-up of ``name``."""
        clients = self._clients.get(name)
        if clients is None:
            clients = (self.node.create_client(ChangeState, f'{self.namespace}/{name}/change_state'),
                       self.node.create_client(GetState, f'{self.namespace}/{name}/get_state'))
            self._clients[name] = clients
        self._pending[name] = _Progress(*clients)
        if name in self.active:
            self.active.remove(name)

    @property
    def pending(self) -> tuple[str, ...]:
        return tuple(self._pending)

    def poll(self) -> list[TransitionFailure]:
        """Advance every pending bring-up where possible; returns the transitions that failed (each once)."""
        failures = []
        now = time.monotonic()
        for name, prog in list(self._pending.items()):
            transition_id, label, source, target = BRING_UP[prog.stage]
            if prog.future is None:
                if not prog.change.service_is_ready():
                    continue
                req = ChangeState.Request()
                req.transition.id = transition_id
                prog.future, prog.asked_state, prog.sent_at = prog.change.call_async(req), False, now
                continue
            if not prog.future.done():
                if now - prog.sent_at > ANSWER_TIMEOUT_S and prog.get.service_is_ready():
                    prog.future, prog.asked_state, prog.sent_at = prog.get.call_async(GetState.Request()), True, now
                continue
            result = prog.future.result()
            prog.future = None
            if prog.asked_state:
                state = result.current_state.label if result is not None else ''
                if state == source:
                    continue                       # the request was lost: sent again on the next poll
                ok = state == target
            else:
                ok = result is not None and result.success
            if not ok:
                failures.append(TransitionFailure(name, label))
                del self._pending[name]
                continue
            prog.stage += 1
            if prog.stage == len(BRING_UP):
                del self._pending[name]
                self.active.append(name)
        return failures

    def close(self) -> None:
        for clients in self._clients.values():
            for client in clients:
                self.node.destroy_client(client)
        self._clients.clear()
