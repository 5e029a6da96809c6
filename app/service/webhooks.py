"""Webhooks: when a job with a ``callback_url`` ends, its summary is POSTed there, signed, and retried.

The transaction that finishes a job stores its first delivery (``Repository._schedule_webhook``), whichever
process finishes it; a :class:`WebhookDispatcher` runs in every server process and sends the deliveries that
are due. It claims each one with a conditional update before sending it, so several processes sharing the
database never send the same attempt twice, and everything is in the database, so a restart loses nothing.
A claim held by a process that died expires after the request timeout and another process sends it again:
delivery is at least once, and the ``X-TensorCoord-Delivery`` header (the same on every attempt) lets a
receiver drop a repeat.

Signature (the scheme Stripe uses): ``X-TensorCoord-Signature: t=<unix seconds>,v1=<hex>`` where ``<hex>`` is
HMAC-SHA256 with the solve's ``callback_secret`` over ``"<t>." + body``; no secret, no signature header.
"""

from __future__ import annotations

import asyncio
import hashlib
import hmac
import ipaddress
import logging
import os
import socket
import time
import uuid
from datetime import timedelta

import httpx

from app.core.domain import DomainError
from app.service.models import WebhookDelivery, utcnow
from app.service.repository import Repository
from app.service.settings import Settings

log = logging.getLogger("tensor_coord.webhooks")

SIGNATURE_HEADER = "X-TensorCoord-Signature"
BATCH = 20


def signature(secret: str, timestamp: int, body: bytes) -> str:
    """The ``X-TensorCoord-Signature`` value of ``body`` sent at ``timestamp``."""
    digest = hmac.new(secret.encode(), f"{timestamp}.".encode() + body, hashlib.sha256).hexdigest()
    return f"t={timestamp},v1={digest}"


def verify_signature(secret: str, header: str, body: bytes, tolerance: float = 300.0) -> bool:
    """What a receiver checks: a ``v1`` that matches and a timestamp within ``tolerance`` seconds of now."""
    parts = dict(part.split("=", 1) for part in header.split(",") if "=" in part)
    try:
        timestamp = int(parts["t"])
    except (KeyError, ValueError):
        return False
    if abs(time.time() - timestamp) > tolerance:
        return False
    expected = signature(secret, timestamp, body).split("v1=", 1)[1]
    return hmac.compare_digest(expected, parts.get("v1", ""))


# ---------------------------------------------------------------- where webhooks may go


# Link-local addresses, where clouds answer with their instance metadata and credentials (169.254.169.254,
# AWS's fd00:ec2::254): refused even when private addresses are allowed, unless the host is listed.
LINK_LOCAL = tuple(ipaddress.ip_network(network) for network in ("169.254.0.0/16", "fe80::/10", "fd00:ec2::254/128"))


def _ip(address: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address:
    ip = ipaddress.ip_address(address.split("%", 1)[0])
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        return ip.ipv4_mapped
    return ip


def _address_problem(address: str, allow_private: bool) -> str | None:
    ip = _ip(address)
    if any(ip.version == network.version and ip in network for network in LINK_LOCAL):
        return (
            f"the link-local or cloud metadata address {address}: refused even with "
            "TENSORCOORD_WEBHOOK_ALLOW_PRIVATE=true (list the host in TENSORCOORD_WEBHOOK_ALLOWED_HOSTS to allow it)"
        )
    if not allow_private and (not ip.is_global or ip.is_multicast):
        return (
            f"the non-public address {address}: webhooks to loopback, private and link-local addresses are "
            "refused (TENSORCOORD_WEBHOOK_ALLOW_PRIVATE=true allows the private ones)"
        )
    return None


async def refused_target(url: str, settings: Settings) -> str | None:
    """Why the service will not send to ``url``, or None when it may.

    A host listed in ``settings.webhook_allowed_hosts`` is always allowed. Any other host is refused when it is,
    or resolves to, a link-local or cloud metadata address (:data:`LINK_LOCAL`); and, unless
    ``settings.webhook_allow_private``, when it is or resolves to a loopback, private or otherwise non-public
    address, or does not resolve."""
    parsed = httpx.URL(url)
    host = parsed.host
    if host.lower() in settings.webhook_allowed_hosts:
        return None
    port = parsed.port or (443 if parsed.scheme == "https" else 80)
    try:
        infos = await asyncio.get_running_loop().getaddrinfo(host, port, type=socket.SOCK_STREAM)
    except (socket.gaierror, UnicodeError) as exc:
        return None if settings.webhook_allow_private else f"the host {host!r} does not resolve ({exc})"
    for *_, sockaddr in infos:
        problem = _address_problem(sockaddr[0], settings.webhook_allow_private)
        if problem is not None:
            return f"the host {host!r} is {problem}"
    return None


async def check_callback_url(url: str | None, settings: Settings) -> None:
    """Raise a ``DomainError`` at ``callback_url`` (a 422) for a target the service refuses."""
    if url is None:
        return
    reason = await refused_target(url, settings)
    if reason is not None:
        raise DomainError("callback_url", reason)


# ---------------------------------------------------------------- sending


def retry_delay(attempt: int, settings: Settings) -> float | None:
    """Seconds from the failure of attempt ``attempt`` (from 1) to the next one, or None after the last."""
    if attempt >= settings.webhook_max_attempts:
        return None
    return settings.webhook_retry_delay * settings.webhook_backoff_factor ** (attempt - 1)


class WebhookDispatcher:
    """Sends the due deliveries of the database, every ``webhook_poll_interval`` seconds."""

    def __init__(self, repository: Repository, settings: Settings):
        self.repository = repository
        self.settings = settings
        self.claimer = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
        self._task: asyncio.Task | None = None
        self._http: httpx.AsyncClient | None = None

    def start(self) -> None:
        self._http = httpx.AsyncClient(timeout=self.settings.webhook_timeout, follow_redirects=False)
        self._task = asyncio.create_task(self._run(), name="webhook-dispatcher")

    async def stop(self) -> None:
        if self._task is not None:
            self._task.cancel()
            await asyncio.gather(self._task, return_exceptions=True)
        if self._http is not None:
            await self._http.aclose()

    async def _run(self) -> None:
        while True:
            try:
                await self.dispatch_due()
            except Exception:  # the database was busy or gone: try again at the next round
                log.exception("webhook dispatch failed")
            await asyncio.sleep(self.settings.webhook_poll_interval)

    async def dispatch_due(self) -> int:
        """Claim and send the deliveries due now; returns how many this process sent."""
        repo = self.repository
        now = utcnow()
        due = await asyncio.to_thread(repo.due_deliveries, now, BATCH)
        lease = timedelta(seconds=2 * self.settings.webhook_timeout + 5)
        claimed = []
        for delivery_id in due:
            delivery = await asyncio.to_thread(repo.claim_delivery, delivery_id, self.claimer, now, now + lease)
            if delivery is not None:
                claimed.append(delivery)
        await asyncio.gather(*(self._deliver(delivery) for delivery in claimed))
        return len(claimed)

    async def _deliver(self, delivery: WebhookDelivery) -> None:
        attempted_at = utcnow()
        started = time.perf_counter()
        response_status, error = await self._post(delivery)
        duration_ms = (time.perf_counter() - started) * 1000
        delivered = response_status is not None and 200 <= response_status < 300
        delay = None if delivered else retry_delay(delivery.attempt, self.settings)
        retry_at = attempted_at + timedelta(seconds=delay) if delay is not None else None
        recorded = await asyncio.to_thread(
            self.repository.record_delivery,
            delivery.id,
            self.claimer,
            delivered=delivered,
            response_status=response_status,
            error=error,
            attempted_at=attempted_at,
            duration_ms=duration_ms,
            retry_at=retry_at,
        )
        outcome = "delivered" if delivered else f"failed ({error or response_status})"
        log.info(
            "webhook %s attempt %d: %s%s",
            delivery.event,
            delivery.attempt,
            outcome,
            "" if recorded else "; its claim had expired, outcome not recorded",
            extra={"job_id": delivery.job_id},
        )

    async def _post(self, delivery: WebhookDelivery) -> tuple[int | None, str | None]:
        """POST the delivery: the receiver's status (None when none came) and what went wrong, if anything."""
        reason = await refused_target(delivery.url, self.settings)  # again: the name may resolve elsewhere now
        if reason is not None:
            return None, reason
        body = delivery.payload.encode()
        headers = {
            "Content-Type": "application/json",
            "User-Agent": "tensor-coord-webhooks",
            "X-TensorCoord-Event": delivery.event,
            "X-TensorCoord-Delivery": f"{delivery.job_id}.{delivery.event}",
            "X-TensorCoord-Attempt": str(delivery.attempt),
        }
        secret = await asyncio.to_thread(self.repository.job_secret, delivery.job_id)
        if secret:
            headers[SIGNATURE_HEADER] = signature(secret, int(time.time()), body)
        try:
            response = await self._http.post(delivery.url, content=body, headers=headers)
        except httpx.HTTPError as exc:
            return None, f"{type(exc).__name__}: {exc}"[:500]
        if response.is_success:
            return response.status_code, None
        return response.status_code, f"HTTP {response.status_code}"
