"""Telemetry out of the service: one XPUB socket (SUB clients connect as to a PUB)
carrying the topics tlm (tick batches), evt (events) and sta (status), each with its
own `seq` so subscribers count what they lost.

A slow or dead subscriber never slows the loop: every send is NOBLOCK with a bounded
high-water mark. The socket is an XPUB with XPUB_NODROP so that a full queue shows up
as EAGAIN and is *counted* (a plain PUB drops silently and the server could not say
what it dropped); the dropped message is not sent to anyone, and its seq is spent,
so every subscriber sees the gap.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import zmq

from controller import protocol as P


class TelemetryPublisher:
    def __init__(self, ctx: zmq.Context, endpoint: str, hwm: int) -> None:
        s = ctx.socket(zmq.XPUB)
        s.setsockopt(zmq.SNDHWM, hwm)
        s.setsockopt(zmq.XPUB_NODROP, 1)
        s.setsockopt(zmq.LINGER, 0)
        s.bind(endpoint)
        self.socket = s
        self.endpoint = s.getsockopt_string(zmq.LAST_ENDPOINT)
        self.seq = {P.TOPIC_TLM: 0, P.TOPIC_EVT: 0, P.TOPIC_STA: 0}
        self.sent = {P.TOPIC_TLM: 0, P.TOPIC_EVT: 0, P.TOPIC_STA: 0}
        self.dropped = {P.TOPIC_TLM: 0, P.TOPIC_EVT: 0, P.TOPIC_STA: 0}
        self.subscriptions = 0

    def _send(self, topic: bytes, payload: bytes) -> bool:
        try:
            self.socket.send_multipart((topic, payload), flags=zmq.NOBLOCK, copy=True)
        except zmq.Again:
            self.dropped[topic] += 1
            return False
        self.sent[topic] += 1
        return True

    def next_seq(self, topic: bytes) -> int:
        s = self.seq[topic]
        self.seq[topic] = s + 1
        return s

    def batch(self, k0: int, n: int, dt_s: float, arrays: dict[str, np.ndarray], start: int) -> bool:
        payload = P.encode_tlm(self.next_seq(P.TOPIC_TLM), k0, n, dt_s, arrays, start)
        return self._send(P.TOPIC_TLM, payload)

    def event(self, kind: str, t_s: float, **fields: Any) -> bool:
        msg = {"v": P.VERSION, "seq": self.next_seq(P.TOPIC_EVT), "kind": kind, "t": t_s, **fields}
        return self._send(P.TOPIC_EVT, P.pack(msg))

    def status(self, status: dict[str, Any]) -> bool:
        msg = {"v": P.VERSION, "seq": self.next_seq(P.TOPIC_STA), **status}
        return self._send(P.TOPIC_STA, P.pack(msg))

    def drain_subscriptions(self) -> None:
        """Read (and count) subscribe/unsubscribe messages so they never pile up."""
        s = self.socket
        while True:
            try:
                m = s.recv(zmq.NOBLOCK)
            except zmq.Again:
                return
            if m[:1] == b"\x01":
                self.subscriptions += 1
            elif m[:1] == b"\x00":
                self.subscriptions -= 1

    def close(self) -> None:
        self.socket.close(0)
