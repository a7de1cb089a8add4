"""A small ``foxglove.sdk.v1`` client, as Foxglove or PlotJuggler would speak to the bridge:
for the tests (tests/test_live.py) and the benchmark (bench/live.py), not for users.

It needs the ``websockets`` package (requirements/dev.txt).  The connection runs in an asyncio
loop in a thread of its own; the methods are synchronous and wait with deadlines.  Messages are
kept per subscription as (log time ns, payload bytes), or only counted (``keep=False``).

Protocol (the subset used): text frames are JSON with an ``op`` (serverInfo, advertise,
advertiseServices, parameterValues, status, serviceCallFailure; the client sends subscribe,
getParameters, setParameters, subscribeParameterUpdates); binary frames start with an opcode:
server 0x01 message data (u32 subscription id, u64 log time, payload), 0x02 time (u64),
0x03 service call response (u32 service id, u32 call id, u32 encoding length, encoding,
payload); client 0x02 service call request (same layout as the response).
"""
from __future__ import annotations

import asyncio
import json
import struct
import threading
import time
from collections import defaultdict

SUBPROTOCOL = 'foxglove.sdk.v1'


class ProbeClient:
    """Connect to ``url``; ``read=False`` connects and never reads (a stalled client);
    ``receive_buffer``: the socket's receive buffer in bytes (set before it connects: a small
    one makes a client that stops reading push back on the server after a few kB instead of
    the megabytes the kernel's autotuning would take in first)."""

    def __init__(self, url: str, *, keep: bool = True, read: bool = True,
                 timeout: float = 10.0, receive_buffer: int | None = None) -> None:
        self.url = url
        self.keep = keep
        self.read = read
        self.receive_buffer = receive_buffer
        self.server_info: dict | None = None
        self.channels: dict[int, dict] = {}
        self.services: dict[str, dict] = {}
        self.statuses: list[dict] = []
        self.parameter_replies: dict[str, list[dict]] = {}
        self.parameter_updates: list[dict] = []
        self.times: list[int] = []
        self.messages: dict[int, list[tuple[int, bytes]]] = defaultdict(list)
        self.counts: dict[int, int] = defaultdict(int)
        self.last_log_time: dict[int, int] = {}
        self.subscriptions: dict[int, int] = {}      # subscription id → channel id
        self.service_replies: dict[int, tuple[str, bytes]] = {}
        self.service_failures: dict[int, str] = {}
        self.errors: list[str] = []
        self._next_id = 1
        self._stalled = False
        self._ws = None
        self._loop = asyncio.new_event_loop()
        self._ready = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name='probe-client')
        self._thread.start()
        if not self._ready.wait(timeout) or self._ws is None:
            raise TimeoutError(f'could not connect to {url}: {self.errors}')

    # --- the loop ------------------------------------------------------------------------

    def _run(self) -> None:
        asyncio.set_event_loop(self._loop)
        self._loop.run_until_complete(self._main())

    async def _main(self) -> None:
        import websockets
        try:
            sock = None
            if self.receive_buffer:
                import socket
                import urllib.parse
                address = urllib.parse.urlsplit(self.url)
                sock = socket.socket(socket.AF_INET6 if ':' in (address.hostname or '')
                                     else socket.AF_INET, socket.SOCK_STREAM)
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, self.receive_buffer)
                sock.setblocking(False)
                await self._loop.sock_connect(sock, (address.hostname, address.port))
            self._ws = await websockets.connect(self.url, subprotocols=[SUBPROTOCOL],
                                                max_size=None, max_queue=16 if self.read
                                                else 1, sock=sock)
        except Exception as error:  # noqa: BLE001 - reported by the constructor
            self.errors.append(repr(error))
            self._ready.set()
            return
        self._ready.set()
        if not self.read:
            await self._ws.wait_closed()
            return
        try:
            async for frame in self._ws:
                if isinstance(frame, str):
                    self._on_text(json.loads(frame))
                else:
                    self._on_binary(frame)
                if self._stalled:
                    # Stop reading: websockets buffers a few frames, then stops reading the
                    # socket, and TCP pushes back on the server (a stalled browser tab).
                    await self._ws.wait_closed()
                    return
        except Exception as error:  # noqa: BLE001 - the connection ended
            self.errors.append(repr(error))

    def _on_text(self, msg: dict) -> None:
        op = msg.get('op')
        if op == 'serverInfo':
            self.server_info = msg
        elif op == 'advertise':
            for channel in msg['channels']:
                self.channels[channel['id']] = channel
        elif op == 'unadvertise':
            for channel_id in msg.get('channelIds', []):
                self.channels.pop(channel_id, None)
        elif op == 'advertiseServices':
            for service in msg['services']:
                self.services[service['name']] = service
        elif op == 'parameterValues':
            if msg.get('id') is not None:
                self.parameter_replies.setdefault(msg['id'], []).append(msg)
            else:
                self.parameter_updates.append(msg)
        elif op == 'status':
            self.statuses.append(msg)
        elif op == 'serviceCallFailure':
            self.service_failures[msg['callId']] = msg.get('message', '')

    def _on_binary(self, frame: bytes) -> None:
        opcode = frame[0]
        if opcode == 1:
            sub_id, log_time = struct.unpack_from('<IQ', frame, 1)
            self.counts[sub_id] += 1
            self.last_log_time[sub_id] = log_time
            if self.keep:
                self.messages[sub_id].append((log_time, bytes(frame[13:])))
        elif opcode == 2:
            self.times.append(struct.unpack_from('<Q', frame, 1)[0])
        elif opcode == 3:
            _service_id, call_id, length = struct.unpack_from('<III', frame, 1)
            encoding = bytes(frame[13:13 + length]).decode()
            self.service_replies[call_id] = (encoding, bytes(frame[13 + length:]))

    def _send(self, payload) -> None:
        data = json.dumps(payload) if isinstance(payload, dict) else payload
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(10.0)

    # --- requests ------------------------------------------------------------------------------

    def wait(self, condition, timeout: float = 10.0, interval: float = 0.02) -> bool:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if condition():
                return True
            time.sleep(interval)
        return bool(condition())

    def channel_by_topic(self, topic: str) -> dict | None:
        return next((c for c in self.channels.values() if c['topic'] == topic), None)

    def subscribe(self, topics: list[str] | None = None) -> dict[str, int]:
        """Subscribe to these channel topics (None: every advertised channel); topic →
        subscription id."""
        chosen = [c for c in self.channels.values() if topics is None or c['topic'] in topics]
        out = {}
        subscriptions = []
        for channel in chosen:
            sub_id = self._next_id
            self._next_id += 1
            self.subscriptions[sub_id] = channel['id']
            subscriptions.append({'id': sub_id, 'channelId': channel['id']})
            out[channel['topic']] = sub_id
        self._send({'op': 'subscribe', 'subscriptions': subscriptions})
        return out

    def sync(self, timeout: float = 10.0) -> None:
        """Return once the server handled every message this client sent before: a server
        handles one client's messages in order, and answers a subscription to a channel that
        does not exist with a status (the marker waited for here)."""
        marker = 0xFFFF0000 + self._next_id
        self._next_id += 1
        count = len(self.statuses)
        self._send({'op': 'subscribe', 'subscriptions': [{'id': marker, 'channelId': marker}]})
        if not self.wait(lambda: any(str(marker) in s.get('message', '')
                                     for s in self.statuses[count:]), timeout):
            raise TimeoutError('the server did not answer the marker subscription')

    def get_parameters(self, names: list[str], timeout: float = 10.0) -> list[dict]:
        request_id = f'get-{self._next_id}'
        self._next_id += 1
        self._send({'op': 'getParameters', 'parameterNames': names, 'id': request_id})
        if not self.wait(lambda: request_id in self.parameter_replies, timeout):
            raise TimeoutError(f'no parameterValues for {request_id}')
        return self.parameter_replies[request_id][0]['parameters']

    def set_parameters(self, parameters: list[dict], timeout: float = 10.0) -> list[dict]:
        """Send setParameters ([{'name', 'value', 'type'?}]); the immediate reply."""
        request_id = f'set-{self._next_id}'
        self._next_id += 1
        self._send({'op': 'setParameters', 'parameters': parameters, 'id': request_id})
        if not self.wait(lambda: request_id in self.parameter_replies, timeout):
            raise TimeoutError(f'no parameterValues for {request_id}')
        return self.parameter_replies[request_id][0]['parameters']

    def subscribe_parameters(self, names: list[str]) -> None:
        self._send({'op': 'subscribeParameterUpdates', 'parameterNames': names})

    def updated_value(self, name: str):
        """The latest value of ``name`` in a parameter update (None if none came)."""
        for msg in reversed(self.parameter_updates):
            for parameter in msg['parameters']:
                if parameter['name'] == name:
                    return parameter.get('value')
        return None

    def call_service(self, name: str, payload: bytes, timeout: float = 15.0) -> bytes:
        """Call a service with a CDR request; the CDR response (RuntimeError: failure)."""
        service = self.services[name]
        call_id = self._next_id
        self._next_id += 1
        self._send(struct.pack('<BIII', 2, service['id'], call_id, 3) + b'cdr' + payload)
        if not self.wait(lambda: call_id in self.service_replies
                         or call_id in self.service_failures, timeout):
            raise TimeoutError(f'no answer from service {name}')
        if call_id in self.service_failures:
            raise RuntimeError(self.service_failures[call_id])
        return self.service_replies[call_id][1]

    def stall(self) -> None:
        """Stop reading from now on (the connection stays open)."""
        self._stalled = True

    def close(self) -> None:
        """Drop the connection (TCP close without the WebSocket closing handshake, which a
        server with a full queue for this client answers only after a long time-out)."""
        if self._ws is not None and self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._ws.transport.abort)
        self._thread.join(timeout=5.0)
