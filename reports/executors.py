"""Where the grid's runs execute: `run_on_ray` makes each (model, seed) a Ray task (issue 17).

Each task calls `strl.reports.grid.run_one` with its CPU and GPU resources declared, so Ray places
it on any node of the cluster (`address`; a local Ray instance when none is given) and the
files land where the local executor writes them (the results folder must be on a file system
every node sees). A task that fails is retried once (`max_retries=1, retry_exceptions=True`);
one that fails again is reported, after the others finish, in one error naming each failed run.
Progress is a tqdm bar over the finished tasks. `ray` is an optional extra (`pip install
strl[ray]`): the local executor needs nothing.

A cluster address fails fast (issue 29): `check_address` parses it (`host:port`, `ray://host:port`
for Ray Client, or `auto`) and, before Ray is imported, opens a TCP connection and exchanges
HTTP/2 settings with it within `connect_timeout` seconds (Ray's head serves gRPC, i.e. HTTP/2, on
both ports), so a closed port, a silent listener or a server of another protocol is one line
instead of a wait; a `ray://` address without the Ray Client packages (`ray[client]`: grpcio) is
refused before anything connects. Ray's own refusals (a cluster's authentication, a version
mismatch) become one line too, and a Ray this call started is shut down on every way out.
"""

from __future__ import annotations

import ipaddress
import os
import re
import socket
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

from strl.errors import StrlError

__all__ = ["run_on_ray", "RayRunError", "RayAddress", "parse_address", "check_address", "check_ray",
           "CONNECT_TIMEOUT_S"]

CONNECT_TIMEOUT_S = 10.0  # seconds to reach a cluster's address before the run is refused
_HOST = re.compile(r"(?=.{1,253}$)[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}[A-Za-z0-9])?(?:\.[A-Za-z0-9](?:[A-Za-z0-9-]{0,61}"
                   r"[A-Za-z0-9])?)*")
# HTTP/2's client preface and an empty SETTINGS frame (RFC 9113 sections 3.4 and 6.5); a gRPC server answers
# with a SETTINGS frame of its own (frame type 4 in the fourth byte of its 9-byte header)
_H2_PREFACE = b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n" + b"\x00\x00\x00\x04\x00\x00\x00\x00\x00"


class RayRunError(StrlError, RuntimeError):
    """One or more grid runs failed on Ray after their retry."""


@dataclass(frozen=True)
class RayAddress:
    """A parsed `--address`: `client` for a Ray Client address (`ray://`); host None for `auto`."""

    text: str
    host: str | None = None
    port: int | None = None
    client: bool = False


def parse_address(address: str) -> RayAddress:
    """`auto`, `host:port`, `[v6]:port` or `ray://host:port`, checked (host a name or an IP address, port
    1 to 65535); anything else is one `StrlError` line."""
    text = address.strip()
    if text == "auto":
        return RayAddress(text)
    rest, client = (text[len("ray://"):], True) if text.startswith("ray://") else (text, False)
    m = re.fullmatch(r"\[([0-9A-Fa-f:.]+)\]:([0-9]{1,5})|([^:\[\]/@\s]+):([0-9]{1,5})", rest)
    why = ("give host:port (10.0.0.1:6379, say), ray://host:port (Ray Client, port 10001) or auto"
           if "://" not in rest else "the only scheme is ray://")
    if not m or len(text) > 300:
        raise StrlError(f"--address {address[:80]!r}: not a Ray address; {why}")
    host, port = (m.group(1), int(m.group(2))) if m.group(1) else (m.group(3), int(m.group(4)))
    try:
        ipaddress.ip_address(host)
    except ValueError:
        if not _HOST.fullmatch(host) or host.replace(".", "").isdigit():
            raise StrlError(f"--address {address[:80]!r}: {host[:80]!r} is neither a host name nor an IP address") \
                from None
    if not 1 <= port <= 65535:
        raise StrlError(f"--address {address[:80]!r}: port {port} is not in 1..65535")
    return RayAddress(text, host, port, client)


def _probe(addr: RayAddress, timeout: float) -> None:
    """Connect to addr within `timeout` seconds and see an HTTP/2 server answer (skipped past the TCP
    connection under RAY_USE_TLS, where the handshake is TLS's)."""
    where = f"{addr.host}:{addr.port}"
    try:
        with socket.create_connection((addr.host, addr.port), timeout=timeout) as sock:
            if os.environ.get("RAY_USE_TLS", "0") in ("1", "true", "True"):
                return
            sock.settimeout(timeout)
            sock.sendall(_H2_PREFACE)
            head = b""
            while len(head) < 9:
                chunk = sock.recv(9 - len(head))
                if not chunk:
                    break
                head += chunk
    except socket.timeout:
        raise StrlError(f"Ray at {where}: no answer within {timeout:g} s (--connect-timeout); is the cluster's "
                        "head node up and the port open?") from None
    except OSError as exc:
        raise StrlError(f"Ray at {where}: cannot connect ({exc.strerror or type(exc).__name__}); is the cluster's "
                        "head node up at that address?") from None
    if len(head) < 9 or head[3] != 4:
        raise StrlError(f"Ray at {where}: the server there does not speak gRPC (HTTP/2); not a Ray head node's port "
                        "(GCS, default 6379; Ray Client, default 10001)")


def _client_missing() -> bool:
    import importlib.util

    return importlib.util.find_spec("grpc") is None


def check_address(address: str, timeout: float = CONNECT_TIMEOUT_S) -> RayAddress:
    """Parse `address` and reach it within `timeout` seconds, before Ray is imported; one line otherwise."""
    addr = parse_address(address)
    if addr.client and _client_missing():
        raise StrlError(f"--address {addr.text}: a ray:// address needs the Ray Client packages (pip install "
                        "'ray[client]'); or give the head node's host:port")
    if not timeout > 0:
        raise StrlError(f"--connect-timeout must be above 0 seconds, got {timeout}")
    if addr.host is not None:
        _probe(addr, timeout)
    return addr


def _init(ray: Any, address: str | None, num_cpus: int | None) -> None:
    """ray.init, its refusals as one line (shut down again if it got half way)."""
    try:
        ray.init(address=address, num_cpus=None if address else num_cpus, include_dashboard=False,
                 log_to_driver=False, configure_logging=False)
    except Exception as exc:  # noqa: BLE001 - Ray's refusals (AuthenticationError, ConnectionError, ValueError, ...)
        if ray.is_initialized():
            ray.shutdown()
        what = "authentication failed" if type(exc).__name__ == "AuthenticationError" else type(exc).__name__
        line = next((ln.strip() for ln in str(exc).splitlines() if ln.strip()), "")[:300]
        raise StrlError(f"Ray at {address or 'a local instance'}: {what}" + (f" ({line})" if line else "")) from None


def _call(run: Callable[..., Any], name: str, seed: int) -> Any:
    """The task body: Ray's remote needs a plain function, `run` may be a partial."""
    return run(name, seed)


def check_ray(address: str | None, connect_timeout: float = CONNECT_TIMEOUT_S) -> None:
    """Everything `run_on_ray` needs, checked before any work: the ray package, and an address that
    parses and answers within `connect_timeout` seconds."""
    import importlib.util

    if importlib.util.find_spec("ray") is None:
        raise StrlError("--executor ray needs the ray package (pip install 'strl[ray]')")
    address = address if address is not None else os.environ.get("RAY_ADDRESS")  # ray.init's own fallback
    if address:
        check_address(address, connect_timeout)


def run_on_ray(jobs: Sequence[tuple[str, int]], run: Callable[..., Any], *,
               address: str | None = None, cpus: float = 1.0,
               gpus: float = 0.0, progress: bool = True, num_cpus: int | None = None,
               connect_timeout: float = CONNECT_TIMEOUT_S) -> list[str]:
    """Run `run(name, seed)` for every job as a Ray task; returns the run folders. `num_cpus`
    sizes a local instance (ignored with an `address`, which must answer within `connect_timeout`
    seconds: `check_address`)."""
    check_ray(address, connect_timeout)
    import ray

    if not jobs:
        return []
    started = not ray.is_initialized()
    if started:
        _init(ray, address, num_cpus)
    try:
        task = ray.remote(num_cpus=cpus, num_gpus=gpus, max_retries=1, retry_exceptions=True)(_call)
        shared = ray.put(run)
        refs = {task.remote(shared, name, seed): (name, seed) for name, seed in jobs}
        done, failed = [], []
        pending = list(refs)
        with tqdm(total=len(refs), desc="grid on ray", unit="run", disable=None if progress else True) as bar:
            while pending:
                ready, pending = ray.wait(pending, num_returns=1)
                for ref in ready:
                    try:
                        done.append(ray.get(ref))
                    except Exception as exc:  # noqa: BLE001 - reported for every run, after the others
                        name, seed = refs[ref]
                        failed.append(
                            f"{name}/seed{seed}: "
                            f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else type(exc).__name__}")
                    bar.update(1)
        if failed:
            raise RayRunError(f"{len(failed)} of {len(refs)} runs failed on Ray after a retry: " + "; ".join(failed))
        return done
    finally:
        if started:
            ray.shutdown()
