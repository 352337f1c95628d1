"""The other end of a running matcher_node over real DDS: what the demo, the benchmarks and the
node tests talk to it with. It records the node's outputs as CDR bytes by header stamp (so they
can be compared byte for byte with a replay's) and its /diagnostics status, publishes inputs, and
gets and sets the node's parameters; it spins in a thread of its own."""

from __future__ import annotations

import threading
import time
from typing import Any, Callable, Mapping, Optional, TypeVar

import rclpy
from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus
from rcl_interfaces.msg import Parameter as ParameterMsg
from rclpy.executors import SingleThreadedExecutor
from rclpy.parameter import Parameter
from rclpy.parameter_client import AsyncParameterClient
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message

from .conversions import stamp_to_ns
from .messages import diagnostics_name
from .node_base import NODE_NAME

T = TypeVar("T")
# s; longer than any parameter callback of the node takes (a weights reload: ~1 s), so a resend never
# overtakes a slow answer in practice
SERVICE_RESEND_S = 10.0


class PeerTimeout(AssertionError):
    """A wait of NodePeer that ran out. An AssertionError, so that a test reports it as a failed
    expectation (with what was awaited) and tools can catch it like any error."""


class NodePeer:
    """Talks to the matcher_node in ``namespace`` ("" = the root) from a node of its own there.

    outputs: the node's output topics to record (name relative to the namespace -> message
    class); ``self.outputs[name]`` maps header stamp (ns) -> CDR bytes, as received. The latest
    DiagnosticStatus of the node is ``self.status`` (its key/values ``self.diagnostics``), and
    ``diagnostics_seen`` counts them. Every wait re-checks its predicate on each message and every
    0.1 s (graph changes arrive without one) and raises PeerTimeout when it runs out; a subclass
    recording more takes ``cond`` around its changes and notifies it.
    """

    def __init__(self, context: Any, namespace: str = "", outputs: Mapping[str, type] = {},
                 node_name: str = "stfm_peer", qos_depth: int = 50) -> None:
        self.namespace = namespace.rstrip("/")
        self.node = rclpy.create_node(node_name, namespace=self.namespace or "/", context=context)
        self.cond = threading.Condition()
        self._qos = QoSProfile(depth=qos_depth)  # reliable: reaches best-effort and reliable subscribers
        self._diagnostics_name = diagnostics_name(f"{self.namespace}/{NODE_NAME}")
        self.outputs: dict[str, dict[int, bytes]] = {name: {} for name in outputs}
        self.status: Optional[DiagnosticStatus] = None
        self.diagnostics: Optional[dict[str, str]] = None
        self.diagnostics_seen = 0
        for name, cls in outputs.items():
            self.node.create_subscription(cls, name, lambda raw, n=name, c=cls: self._on_output(n, c, raw),
                                          self._qos, raw=True)
        self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diagnostics, self._qos)
        self.params = AsyncParameterClient(self.node, f"{self.namespace}/{NODE_NAME}")
        self.executor = SingleThreadedExecutor(context=context)
        self.executor.add_node(self.node)
        self._spinner = threading.Thread(target=self.executor.spin, daemon=True)
        self._spinner.start()

    # -- receiving ---------------------------------------------------------------------------------
    def _on_output(self, name: str, cls: type, raw: bytes) -> None:
        stamp = stamp_to_ns(deserialize_message(raw, cls).header.stamp)
        with self.cond:
            self.outputs[name][stamp] = raw
            self.cond.notify_all()

    def _on_diagnostics(self, msg: DiagnosticArray) -> None:
        for status in msg.status:
            if status.name == self._diagnostics_name:
                with self.cond:
                    self.status = status
                    self.diagnostics = {kv.key: kv.value for kv in status.values}
                    self.diagnostics_seen += 1
                    self.cond.notify_all()

    def wait(self, predicate: Callable[[], Optional[T]], what: str, timeout: float) -> T:
        """predicate() once it is neither None nor False; PeerTimeout naming ``what`` after ``timeout`` s."""
        deadline = time.monotonic() + timeout
        with self.cond:
            while (value := predicate()) is None or value is False:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise PeerTimeout(f"timed out after {timeout:.0f} s waiting for {what}")
                self.cond.wait(min(remaining, 0.1))
            return value

    def fresh_diagnostics(self, timeout: float) -> dict[str, str]:
        """The key/values of a diagnostics message published after this call (the second one
        from now: the first may have been on its way already)."""
        seen = self.diagnostics_seen
        self.wait(lambda: self.diagnostics_seen >= seen + 2, "two fresh /diagnostics messages", timeout)
        assert self.diagnostics is not None
        return self.diagnostics

    def forget_outputs(self) -> None:
        with self.cond:
            for store in self.outputs.values():
                store.clear()

    def count(self, key: str) -> int:
        """An integer figure of the latest diagnostics (0 before the first)."""
        return int(self.diagnostics[key]) if self.diagnostics else 0

    def wait_count_above(self, key: str, before: int, timeout: float) -> int:
        return self.wait(lambda: self.count(key) if self.count(key) > before else None, f"{key} > {before}",
                         timeout)

    # -- sending -----------------------------------------------------------------------------------
    def publisher(self, cls: type, topic: str) -> Any:
        """A publisher of ``cls`` on ``topic`` (relative names are in the namespace)."""
        return self.node.create_publisher(cls, topic, self._qos)

    def call(self, send: Callable[[], Any], what: str, timeout: float) -> Any:
        """The response of a service request ``send()`` (returning a future), sent again every
        SERVICE_RESEND_S: a request answered before the client's reply reader is matched (DDS
        discovery, even after wait_for_service) is lost, as CI saw once. Parameter requests are
        idempotent, so a resend is safe."""
        deadline = time.monotonic() + timeout
        while True:
            future = send()
            try:
                self.wait(future.done, what, max(0.0, min(SERVICE_RESEND_S, deadline - time.monotonic())))
                return future.result()
            except PeerTimeout:
                if time.monotonic() >= deadline:
                    raise PeerTimeout(f"timed out after {timeout:.0f} s waiting for {what}") from None

    def set(self, timeout: float, **values: Any) -> list[Any]:
        """Set the node's parameters; its SetParametersResult per value."""
        parameters = [Parameter(name, value=v) for name, v in values.items()]
        response = self.call(lambda: self.params.set_parameters(parameters), f"set_parameters {values}", timeout)
        return list(response.results)

    def get(self, name: str, timeout: float) -> Any:
        response = self.call(lambda: self.params.get_parameters([name]), f"get_parameters {name}", timeout)
        return Parameter.from_parameter_msg(ParameterMsg(name=name, value=response.values[0])).value

    def close(self) -> None:
        self.executor.shutdown(timeout_sec=5)
        self.node.destroy_node()
