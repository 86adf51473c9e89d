"""Fault-injecting relays, run as their own process between two real endpoints.

``udp``: a seeded UDP relay (MAVLink between the simulator and a companion, or a Zenoh
``udp/`` link). Every datagram, in each direction, is dropped with probability ``--drop``;
otherwise delayed by U(0, ``--delay-max-ms``) with probability ``--delay``, held back behind
the next datagram with probability ``--reorder`` and sent twice with probability ``--dup``.
Each client address that sends to a listen port gets its own upstream socket, so the far end
sees one peer per client (as without the relay).

``tcp``: a TCP relay (MAVLink ``--link tcp``, Zenoh ``tcp/``). A chunk is delayed by
U(0, ``--delay-max-ms``) with probability ``--delay``; order is kept (a stream cannot reorder:
a late chunk holds back the ones behind it, as a retransmission does). Partitions at run time:
SIGUSR1 partitions, SIGUSR2 heals. ``--partition-mode blackhole`` keeps the connections and
discards what they carry; ``reset`` closes them and closes every new one at once. A
connection that lived through a partition is closed at the heal (its stream lost bytes).

Both print ``ready`` once every listen socket is bound, write their counts (JSON) to
``--counts`` every 0.5 s, on SIGHUP and on exit (SIGTERM/SIGINT), and exit 0.

    python tests/faults/relays.py udp --pair 15000:14540 --drop 0.1 --seed 3 --counts c.json
    python tests/faults/relays.py tcp --pair 7600:7447 --partition-mode blackhole --counts c.json
"""

from __future__ import annotations

import argparse
import contextlib
import heapq
import itertools
import json
import os
import random
import selectors
import signal
import socket
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

COUNT_KEYS = ("forwarded", "dropped", "delayed", "duplicated", "reordered", "bytes")
_RECV_BYTES = 65535


@dataclass(frozen=True, slots=True, kw_only=True)
class FaultModel:
    """Per-datagram (UDP) or per-chunk (TCP) fault probabilities; delays in milliseconds."""

    drop: float = 0.0
    delay: float = 0.0
    delay_max_ms: float = 200.0
    duplicate: float = 0.0
    reorder: float = 0.0
    drop_min_bytes: int = 0  # only datagrams at least this long may be dropped

    def __post_init__(self) -> None:
        for name in ("drop", "delay", "duplicate", "reorder"):
            value = getattr(self, name)
            if not 0.0 <= value <= 1.0:
                raise ValueError(f"{name}={value} must be a probability in [0, 1]")
        if not 0.0 <= self.delay_max_ms <= 10_000.0:
            raise ValueError(f"delay_max_ms={self.delay_max_ms} must be in [0, 10000]")


def _counts() -> dict[str, int]:
    return dict.fromkeys(COUNT_KEYS, 0)


@dataclass
class Scheduler:
    """Actions due at monotonic times (delayed sends), in due order, ties in arrival order."""

    heap: list[tuple[float, int, Callable[[], None]]] = field(default_factory=list)
    order: itertools.count[int] = field(default_factory=itertools.count)

    def at(self, due_s: float, action: Callable[[], None]) -> None:
        heapq.heappush(self.heap, (due_s, next(self.order), action))

    def run_due(self, now_s: float) -> None:
        while self.heap and self.heap[0][0] <= now_s:
            heapq.heappop(self.heap)[2]()

    def timeout_s(self, now_s: float, cap_s: float) -> float:
        return cap_s if not self.heap else max(0.0, min(cap_s, self.heap[0][0] - now_s))


class Direction:
    """One direction of one link: its fault draws (seeded) and counts."""

    def __init__(self, model: FaultModel, seed: int, scheduler: Scheduler) -> None:
        self.model = model
        self.rng = random.Random(seed)
        self.scheduler = scheduler
        self.counts = _counts()
        self.held: tuple[bytes, Callable[[bytes], None]] | None = None

    def datagram(self, data: bytes, send: Callable[[bytes], None]) -> None:
        """Apply the fault model to one datagram (drop, delay, reorder, duplicate)."""
        m, rng = self.model, self.rng
        # Every draw is made for every datagram, so one probability does not shift the others.
        drop, delay, reorder, dup = rng.random(), rng.random(), rng.random(), rng.random()
        delay_s = rng.uniform(0.0, m.delay_max_ms) / 1000.0
        if drop < m.drop and len(data) >= m.drop_min_bytes:
            self.counts["dropped"] += 1
            return
        copies = 2 if dup < m.duplicate else 1
        if copies == 2:
            self.counts["duplicated"] += 1

        def out() -> None:
            for _ in range(copies):
                self._send(data, send)

        if delay < m.delay:
            self.counts["delayed"] += 1
            self.scheduler.at(time.monotonic() + delay_s, out)
            return
        if reorder < m.reorder and self.held is None:
            self.counts["reordered"] += 1
            self.held = (data, send)  # goes out right after the next datagram
            if copies == 2:
                self._send(data, send)
            return
        out()
        if self.held is not None:
            held, self.held = self.held, None
            self._send(*held)

    def _send(self, data: bytes, send: Callable[[bytes], None]) -> None:
        try:
            send(data)
        except OSError:
            self.counts["dropped"] += 1  # nobody listening (yet): the datagram is lost
            return
        self.counts["forwarded"] += 1
        self.counts["bytes"] += len(data)

    def flush_held(self) -> None:
        if self.held is not None:
            held, self.held = self.held, None
            self._send(*held)


class Relay:
    """The process: a selector loop over every socket, the scheduler, signals, counts."""

    def __init__(self, counts_path: Path | None) -> None:
        self.selector = selectors.DefaultSelector()
        self.scheduler = Scheduler()
        self.counts_path = counts_path
        self.links: dict[str, dict[str, Direction]] = {}
        self.stopping = False
        self.partitioned = False
        self.partitions = 0
        self.heals = 0
        self.extra: dict[str, int] = {}
        self._dump_requested = False

    def register(self, sock: socket.socket, handler: Callable[[], None]) -> None:
        sock.setblocking(False)
        self.selector.register(sock, selectors.EVENT_READ, handler)

    def unregister(self, sock: socket.socket) -> None:
        with contextlib.suppress(KeyError, ValueError):
            self.selector.unregister(sock)
        sock.close()

    def link_extra(self, name: str) -> dict[str, Any]:
        """Per-link facts besides the counts (override)."""
        return {}

    def document(self) -> dict[str, Any]:
        total = _counts()
        links: dict[str, Any] = {}
        for name, directions in self.links.items():
            links[name] = {d: dict(x.counts) for d, x in directions.items()}
            links[name].update(self.link_extra(name))
            for x in directions.values():
                for key in COUNT_KEYS:
                    total[key] += x.counts[key]
        return {
            "pid": os.getpid(),
            "partitioned": self.partitioned,
            "partitions": self.partitions,
            "heals": self.heals,
            **self.extra,
            "total": total,
            "links": links,
        }

    def write_counts(self) -> None:
        if self.counts_path is None:
            return
        tmp = self.counts_path.with_suffix(".tmp")
        tmp.write_text(json.dumps(self.document(), indent=1, sort_keys=True))
        tmp.replace(self.counts_path)

    def on_partition(self) -> None:
        """SIGUSR1 (override: what a partition does)."""
        self.partitioned = True
        self.partitions += 1

    def on_heal(self) -> None:
        """SIGUSR2 (override)."""
        self.partitioned = False
        self.heals += 1

    def run(self) -> int:
        pending: list[int] = []
        for signum in (
            signal.SIGTERM,
            signal.SIGINT,
            signal.SIGHUP,
            signal.SIGUSR1,
            signal.SIGUSR2,
        ):
            signal.signal(signum, lambda s, _f: pending.append(s))
        print("ready", flush=True)
        last_write = 0.0
        while not self.stopping:
            now = time.monotonic()
            for event_key, _ in self.selector.select(self.scheduler.timeout_s(now, 0.05)):
                event_key.data()
            self.scheduler.run_due(time.monotonic())
            while pending:
                signum = pending.pop(0)
                if signum in (signal.SIGTERM, signal.SIGINT):
                    self.stopping = True
                elif signum == signal.SIGUSR1:
                    self.on_partition()
                elif signum == signal.SIGUSR2:
                    self.on_heal()
                self._dump_requested = True
            if self._dump_requested or time.monotonic() - last_write > 0.5:
                self._dump_requested = False
                last_write = time.monotonic()
                self.write_counts()
        self.write_counts()
        return 0


class UdpRelay(Relay):
    """Listen ports → targets; one upstream socket per client address."""

    def __init__(
        self, pairs: list[tuple[int, int]], model: FaultModel, seed: int, counts_path: Path | None
    ) -> None:
        super().__init__(counts_path)
        self.model = model
        self.seed = seed
        self.upstreams: dict[str, dict[tuple[str, int], socket.socket]] = {}
        self.answered: dict[str, set[tuple[str, int]]] = {}  # clients that got an answer
        for index, (listen, target) in enumerate(pairs):
            sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
            sock.bind(("127.0.0.1", listen))
            name = f"{listen}->{target}"
            up = Direction(model, seed * 1000 + 2 * index, self.scheduler)
            down = Direction(model, seed * 1000 + 2 * index + 1, self.scheduler)
            self.links[name] = {"up": up, "down": down}
            upstreams: dict[tuple[str, int], socket.socket] = {}
            self.upstreams[name] = upstreams
            self.answered[name] = set()
            self.register(sock, self._listener(sock, target, up, down, upstreams))

    def link_extra(self, name: str) -> dict[str, Any]:
        return {"clients": len(self.upstreams[name]), "answered": len(self.answered[name])}

    def _listener(
        self,
        sock: socket.socket,
        target: int,
        up: Direction,
        down: Direction,
        upstreams: dict[tuple[str, int], socket.socket],
    ) -> Callable[[], None]:
        def on_readable() -> None:
            for _ in range(64):
                try:
                    data, client = sock.recvfrom(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    continue  # ICMP unreachable from an earlier send: not a datagram
                upstream = upstreams.get(client)
                if upstream is None:
                    upstream = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                    upstream.bind(("127.0.0.1", 0))
                    upstreams[client] = upstream
                    answered = self.answered[f"{sock.getsockname()[1]}->{target}"]
                    self.register(upstream, self._upstream(upstream, sock, client, down, answered))
                up.datagram(data, _sender(upstream, ("127.0.0.1", target)))

        return on_readable

    def _upstream(
        self,
        upstream: socket.socket,
        listener: socket.socket,
        client: tuple[str, int],
        down: Direction,
        answered: set[tuple[str, int]],
    ) -> Callable[[], None]:
        def on_readable() -> None:
            for _ in range(64):
                try:
                    data = upstream.recv(_RECV_BYTES)
                except (BlockingIOError, InterruptedError):
                    return
                except OSError:
                    continue
                answered.add(client)
                down.datagram(data, _sender(listener, client))

        return on_readable


def _sender(sock: socket.socket, address: tuple[str, int]) -> Callable[[bytes], None]:
    def send(data: bytes) -> None:
        sock.sendto(data, address)

    return send


@dataclass
class _Connection:
    client: socket.socket
    server: socket.socket
    out: dict[int, bytearray]  # fileno → bytes waiting to be written to that socket
    release_s: dict[int, float]  # fileno → when the last scheduled chunk is due (order kept)
    partitioned: bool = False


class TcpRelay(Relay):
    """Listen ports → targets; in-order delays; blackhole or reset partitions."""

    def __init__(
        self,
        pairs: list[tuple[int, int]],
        model: FaultModel,
        seed: int,
        counts_path: Path | None,
        partition_mode: str,
    ) -> None:
        super().__init__(counts_path)
        self.model = model
        self.seed = seed
        self.partition_mode = partition_mode
        self.connections: list[_Connection] = []
        self.extra = {"accepted": 0, "refused": 0, "closed_by_partition": 0}
        for index, (listen, target) in enumerate(pairs):
            sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            sock.bind(("127.0.0.1", listen))
            sock.listen(16)
            name = f"{listen}->{target}"
            up = Direction(model, seed * 1000 + 2 * index, self.scheduler)
            down = Direction(model, seed * 1000 + 2 * index + 1, self.scheduler)
            self.links[name] = {"up": up, "down": down}
            self.register(sock, self._acceptor(sock, target, up, down))

    def _acceptor(
        self, sock: socket.socket, target: int, up: Direction, down: Direction
    ) -> Callable[[], None]:
        def on_readable() -> None:
            try:
                client, _ = sock.accept()
            except OSError:
                return
            if self.partitioned and self.partition_mode == "reset":
                self.extra["refused"] += 1
                client.close()
                return
            server = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
            try:
                server.settimeout(2.0)
                server.connect(("127.0.0.1", target))
            except OSError:
                self.extra["refused"] += 1
                server.close()
                client.close()
                return
            for s in (client, server):
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            self.extra["accepted"] += 1
            conn = _Connection(client, server, {}, {}, partitioned=self.partitioned)
            self.connections.append(conn)
            self.register(client, self._pump(conn, client, server, up))
            self.register(server, self._pump(conn, server, client, down))

        return on_readable

    def _pump(
        self, conn: _Connection, src: socket.socket, dst: socket.socket, d: Direction
    ) -> Callable[[], None]:
        def on_readable() -> None:
            try:
                data = src.recv(_RECV_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError:
                data = b""
            if not data:
                self._close(conn)
                return
            if conn.partitioned:
                d.counts["dropped"] += 1  # blackhole: read and discard
                return
            m, rng = self.model, d.rng
            delay, delay_ms = rng.random(), rng.uniform(0.0, m.delay_max_ms)
            now = time.monotonic()
            due = max(now, conn.release_s.get(dst.fileno(), now))
            if delay < m.delay:
                d.counts["delayed"] += 1
                due = max(due, now + delay_ms / 1000.0)
            conn.release_s[dst.fileno()] = due
            self.scheduler.at(due, lambda: self._write(conn, dst, data, d))

        return on_readable

    def _write(self, conn: _Connection, dst: socket.socket, data: bytes, d: Direction) -> None:
        if conn not in self.connections or conn.partitioned:
            d.counts["dropped"] += 1
            return
        try:
            dst.setblocking(True)
            dst.settimeout(2.0)
            dst.sendall(data)
            dst.setblocking(False)
        except OSError:
            self._close(conn)
            return
        d.counts["forwarded"] += 1
        d.counts["bytes"] += len(data)

    def _close(self, conn: _Connection) -> None:
        if conn in self.connections:
            self.connections.remove(conn)
            self.unregister(conn.client)
            self.unregister(conn.server)

    def on_partition(self) -> None:
        super().on_partition()
        for conn in list(self.connections):
            if self.partition_mode == "reset":
                self.extra["closed_by_partition"] += 1
                self._close(conn)
            else:
                conn.partitioned = True

    def on_heal(self) -> None:
        super().on_heal()
        for conn in list(self.connections):
            if conn.partitioned:  # its stream lost bytes: only a new connection is sound
                self.extra["closed_by_partition"] += 1
                self._close(conn)


def _pair(text: str) -> tuple[int, int]:
    try:
        listen, target = (int(x) for x in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} must be LISTEN_PORT:TARGET_PORT") from None
    if not (0 < listen < 65536 and 0 < target < 65536):
        raise argparse.ArgumentTypeError(f"{text!r}: ports must be in 1..65535")
    return listen, target


def _probability(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
    if not 0.0 <= value <= 1.0:
        raise argparse.ArgumentTypeError(f"{text!r} must be in [0, 1]")
    return value


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="relays.py", description=__doc__.split("\n\n")[0])
    parser.add_argument("kind", choices=("udp", "tcp"))
    parser.add_argument(
        "--pair",
        type=_pair,
        action="append",
        required=True,
        metavar="LISTEN:TARGET",
        help="loopback ports (repeat for more links)",
    )
    parser.add_argument("--drop", type=_probability, default=0.0, help="udp only")
    parser.add_argument("--delay", type=_probability, default=0.0)
    parser.add_argument("--delay-max-ms", type=float, default=200.0)
    parser.add_argument(
        "--drop-min-bytes",
        type=int,
        default=0,
        metavar="N",
        help="udp: drop only datagrams of at least N bytes (spares keep-alives)",
    )
    parser.add_argument("--dup", type=_probability, default=0.0, help="udp only")
    parser.add_argument("--reorder", type=_probability, default=0.0, help="udp only")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--counts", type=Path, default=None, metavar="FILE")
    parser.add_argument("--partition-mode", choices=("blackhole", "reset"), default="blackhole")
    args = parser.parse_args(argv)
    try:
        model = FaultModel(drop=args.drop, delay=args.delay, delay_max_ms=args.delay_max_ms,
                           duplicate=args.dup, reorder=args.reorder,
                           drop_min_bytes=args.drop_min_bytes)  # fmt: skip
        if args.kind == "tcp" and (args.drop or args.dup or args.reorder):
            raise ValueError("a TCP stream cannot drop, duplicate or reorder: use --delay")
        relay: Relay
        if args.kind == "udp":
            relay = UdpRelay(args.pair, model, args.seed, args.counts)
        else:
            relay = TcpRelay(args.pair, model, args.seed, args.counts, args.partition_mode)
    except (ValueError, OSError) as exc:
        print(f"relays.py: error: {exc}", file=sys.stderr)
        return 2
    return relay.run()


if __name__ == "__main__":
    sys.exit(main())
